# Kubernetes: one scan as an Indexed Job (one completion per tile), then a stitch Job.
#
#   1. plan (once, writes /work/site.work/manifest.json and prints the tile count N):
#        kubectl run ppsurf-plan --rm -i --restart=Never --image=registry.example/ppsurf-stream:0.1 \
#          --overrides='<the volume of the Jobs below>' -- \
#          ppsurf-stream plan --tile 1.0 /scans/site.laz -o /meshes/site.ply --work-dir /work/site.work
#   2. set `completions` below to N and apply this file: the tiles Job runs;
#   3. when it has completed, create the stitch Job (second document), e.g.
#        kubectl wait --for=condition=complete job/ppsurf-tiles --timeout=24h && kubectl create -f stitch.yaml
#
# JOB_COMPLETION_INDEX is the tile index. Exit 65 (bad input) fails the index for good; exit 75
# (pre-empted by SIGTERM, or the work dir is locked) is retried without counting; a retried
# index is harmless (tile files are idempotent, written by atomic rename).
apiVersion: batch/v1
kind: Job
metadata:
  name: ppsurf-tiles
spec:
  completionMode: Indexed
  completions: 64          # = the tile count printed by `ppsurf-stream plan`
  parallelism: 16
  backoffLimitPerIndex: 2
  maxFailedIndexes: 1000
  podFailurePolicy:
    rules:
      - action: FailIndex
        onExitCodes: { containerName: tile, operator: In, values: [64, 65, 66] }
      - action: Ignore
        onExitCodes: { containerName: tile, operator: In, values: [75] }
      - action: Ignore
        onPodConditions: [{ type: DisruptionTarget }]
  template:
    spec:
      restartPolicy: Never
      terminationGracePeriodSeconds: 60
      containers:
        - name: tile
          image: registry.example/ppsurf-stream:0.1
          args: ["tile", "--work-dir", "/work/site.work", "--threads", "4", "--log-format", "json"]
          resources:
            requests: { cpu: "4", memory: 4Gi }
            limits: { cpu: "4", memory: 4Gi }
          volumeMounts:
            - { name: work, mountPath: /work }
      volumes:
        - name: work
          persistentVolumeClaim: { claimName: ppsurf-work }   # ReadWriteMany (NFS, CephFS, EFS)
---
apiVersion: batch/v1
kind: Job
metadata:
  name: ppsurf-stitch
spec:
  backoffLimit: 3
  podFailurePolicy:
    rules:
      - action: FailJob
        onExitCodes: { containerName: stitch, operator: In, values: [2, 64, 65, 66, 70] }
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: stitch
          image: registry.example/ppsurf-stream:0.1
          args: ["stitch", "--work-dir", "/work/site.work", "--threads", "8", "--log-format", "json",
                 "--progress", "/work/site.work/stitch.progress.jsonl"]
          resources:
            requests: { cpu: "8", memory: 16Gi }
            limits: { cpu: "8", memory: 16Gi }
          volumeMounts:
            - { name: work, mountPath: /work }
            - { name: meshes, mountPath: /meshes }
      volumes:
        - name: work
          persistentVolumeClaim: { claimName: ppsurf-work }
        - name: meshes
          persistentVolumeClaim: { claimName: ppsurf-meshes }
