#!/bin/bash
# Slurm: one scan as an array job — plan on the login/submit node, one array task per tile,
# then the stitch after the whole array. The work directory must be on a filesystem every
# node sees (NFS, Lustre, BeeGFS).
#
#   docs/slurm/ppsurf-array.sh /shared/scans/site.laz /shared/meshes/site.ply
#
# Tiles are idempotent: a retried or requeued task (sbatch --requeue, pre-emption) rewrites the
# same file, and a task whose tile is already done exits at once. A tile that fails on its own
# (runaway growth hitting pipeline.max_tile_evaluations) exits 2; the stitch then lists it and
# exits 2 too (add --allow-partial to mesh the rest with holes).
set -euo pipefail

scan=$1
out=$2
work=${3:-$out.work}
tile=${TILE:-1.0}
threads=${THREADS:-4}

# 1. Plan: reads the scan once into the work directory, prints the tile count.
n=$(ppsurf-stream plan --tile "$tile" "$scan" -o "$out" --work-dir "$work")
echo "planned $n tiles in $work"

# 2. One task per tile (at most 64 at once). SLURM_ARRAY_TASK_ID is the tile index.
array=$(sbatch --parsable --job-name=ppsurf-tile --array=0-$((n - 1))%64 \
  --cpus-per-task="$threads" --mem=4G --time=01:00:00 --requeue \
  --output="$work/slurm-%A_%a.log" \
  --wrap="ppsurf-stream tile --work-dir '$work' --threads $threads")

# 3. Stitch after every task has ended (afterany: a failed tile must not stop the stitch from
#    reporting which tiles failed; it exits 2 then).
sbatch --job-name=ppsurf-stitch --dependency=afterany:"$array" \
  --cpus-per-task="$threads" --mem=16G --time=04:00:00 \
  --output="$work/slurm-stitch-%j.log" \
  --wrap="ppsurf-stream stitch --work-dir '$work' --threads $threads"
