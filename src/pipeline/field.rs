//! Tile fields: what turns a tile's points into an occupancy function over world points. The
//! learned PPSurf engine in the tile's model frame, or a point-driven stand-in (distance to the
//! union of balls around the tile's points) that makes every stage testable without weights.
//! Both are wrapped in the distance cap: lattice points farther than `max_distance` from every
//! tile point are outside without evaluation (growth stops there; DESIGN.md §2).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::plan::{Plan, TileId};
use crate::error::{Error, MeshError};
use crate::mesh::Occupancy;
use crate::mesh::grow::OUTSIDE;

/// Builds the occupancy function of one tile.
pub trait TileField: Sync {
    /// The field of tile `tile` seeing `points` (world, sorted, thinned). `cache` is a file the
    /// field may keep its expensive state in (the learned model's encoded latents), so that a
    /// second build of the same tile in this work directory is cheap.
    fn build<'a>(
        &'a self,
        plan: &Plan,
        tile: TileId,
        points: &[[f64; 3]],
        cache: Option<&std::path::Path>,
    ) -> Result<Box<dyn Occupancy + 'a>, Error>;
    /// A name for the manifest (changes invalidate finished tiles).
    fn describe(&self) -> String;
    /// Binds the field to a work directory before tiles are built there (the learned model
    /// keeps its encoder blocks in it and gathers their points from its spill).
    fn attach(&self, _dir: &std::path::Path) -> Result<(), Error> {
        Ok(())
    }
    /// The world box whose points a tile gathering `[lo, hi)` depends on (its key covers their
    /// content): the box itself, or more where the field takes context from elsewhere.
    fn context_box(&self, _plan: &Plan, lo: [f64; 3], hi: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        (lo, hi)
    }
    /// Turns the tile stage on or off. While it is on, a tile built on a thread keeps block
    /// encodes on other threads waiting from the moment its own blocks are encoded until
    /// [`TileField::tile_done`] on that thread (the learned field; others ignore it). Off
    /// elsewhere: the stitch holds several fields at once and may encode between them.
    fn tile_stage(&self, _on: bool) {}
    /// The tile last built on this thread is finished (results assembled and written).
    fn tile_done(&self) {}
    /// What the encoder-block store of the last [`TileField::attach`] did (fields without
    /// blocks: `None`).
    fn block_stats(&self) -> Option<super::blocks::BlockStats> {
        None
    }
    /// Rough CPU-core seconds per input point (core points of a tile, halo work included), for
    /// `--dry-run` estimates.
    fn core_secs_per_point(&self) -> f64 {
        1e-5
    }
    /// How many nearest tile points a value depends on (the network's largest neighbourhood;
    /// the stand-ins' nearest point). A tile whose gather box cuts through a point's
    /// neighbourhood computes a value there that the owner, seeing the whole neighbourhood,
    /// does not: such margin values are not stored ([`super::tile::run_gathered`]).
    fn neighbours(&self) -> usize {
        1
    }
}

/// Nearest-point distances over a tile's points.
pub struct Nearest {
    tree: Option<ImmutableKdTree<f64, 3>>,
}

impl Nearest {
    /// Builds the tree (an empty cloud gives infinite distances).
    pub fn new(points: &[[f64; 3]]) -> Nearest {
        Nearest { tree: if points.is_empty() { None } else { ImmutableKdTree::new_from_slice(points).ok() } }
    }

    /// Distance to the nearest point.
    #[inline]
    pub fn distance(&self, q: [f64; 3]) -> f64 {
        match &self.tree {
            None => f64::INFINITY,
            Some(t) => t.query(&q).nearest_one::<SquaredEuclidean<f64>>().execute().distance.sqrt(),
        }
    }

    /// Distance to the `k`-th nearest point (the farthest there is when there are fewer).
    pub fn kth_distance(&self, q: [f64; 3], k: usize) -> f64 {
        self.nearest_and_kth(q, k).1
    }

    /// Distances to the nearest and to the `k`-th nearest point, from one search.
    pub fn nearest_and_kth(&self, q: [f64; 3], k: usize) -> (f64, f64) {
        let Some(t) = &self.tree else { return (f64::INFINITY, f64::INFINITY) };
        let Some(k) = std::num::NonZero::new(k.min(t.size())) else { return (f64::INFINITY, f64::INFINITY) };
        let res = t.query(&q).nearest_n::<SquaredEuclidean<f64>>(k).execute();
        let (near, far) = res.iter().fold((f64::INFINITY, 0.0f64), |(a, b), r| (a.min(r.distance), b.max(r.distance)));
        (near.sqrt(), far.sqrt())
    }
}

/// Occupied cells of a grid fine enough that a point in a cell near a query's is certainly
/// within the cap of it: most lattice points lie a voxel or two from the points, where the
/// k-d tree's nearest-point search (0.9 µs; 1.5–1.9 % of a 1M run's samples) is not needed to
/// tell that they are within the cap of `max_distance_voxels` = 6 (session 36).
struct CapCells {
    cells: rustc_hash::FxHashSet<[i64; 3]>,
    inv: f64,
    /// The cells checked around a query's, nearest first.
    offsets: Vec<[i64; 3]>,
}

impl CapCells {
    /// Cell edge over the cap. Two points in cells `o` apart differ by less than
    /// `edge · (|o_a| + 1)` along each axis, so with this edge every cell within one of the
    /// query's and the six two along an axis hold only points within the cap
    /// (`√(2² + 2² + 2²) = √12` and `√(3² + 1 + 1) = √11` against `1 / 0.28 = 3.57`).
    const EDGE: f64 = 0.28;

    fn new(points: &[[f64; 3]], cap: f64) -> Option<CapCells> {
        if !(cap.is_finite() && cap > 0.0) {
            return None;
        }
        let inv = 1.0 / (cap * Self::EDGE);
        let reach = |o: &[i64; 3]| o.iter().map(|v| (v.abs() + 1).pow(2)).sum::<i64>();
        let mut offsets: Vec<[i64; 3]> = (-2..=2i64)
            .flat_map(|x| (-2..=2i64).flat_map(move |y| (-2..=2i64).map(move |z| [x, y, z])))
            .filter(|o| reach(o) <= 12)
            .collect();
        offsets.sort_by_key(reach);
        Some(CapCells { cells: points.iter().map(|p| Self::cell(p, inv)).collect(), inv, offsets })
    }

    #[inline]
    fn cell(p: &[f64; 3], inv: f64) -> [i64; 3] {
        p.map(|v| (v * inv).floor() as i64)
    }

    /// True when a point certainly lies within the cap of `q` (false: not known).
    #[inline]
    fn vouch(&self, q: &[f64; 3]) -> bool {
        let c = Self::cell(q, self.inv);
        // Wrapping: a cell cast from a coordinate beyond ~10¹⁷ m saturates at the ends of
        // i64, where a plain sum would overflow.
        self.offsets.iter().any(|o| self.cells.contains(&[c[0].wrapping_add(o[0]), c[1].wrapping_add(o[1]), c[2].wrapping_add(o[2])]))
    }
}

/// Wraps a field: points farther than `max_distance` from the tile's points are outside.
pub struct Capped<'a> {
    inner: Box<dyn Occupancy + 'a>,
    near: Nearest,
    cells: Option<CapCells>,
    max_distance: f64,
    /// Points answered by the cap.
    pub capped: u64,
    idx: Vec<usize>,
    sub: Vec<[f64; 3]>,
    vals: Vec<f32>,
    within: Vec<bool>,
}

impl<'a> Capped<'a> {
    /// The capped field.
    pub fn new(inner: Box<dyn Occupancy + 'a>, points: &[[f64; 3]], max_distance: f64) -> Capped<'a> {
        Capped {
            inner,
            near: Nearest::new(points),
            cells: CapCells::new(points, max_distance),
            max_distance,
            capped: 0,
            idx: Vec::new(),
            sub: Vec::new(),
            vals: Vec::new(),
            within: Vec::new(),
        }
    }

    /// How far from `q` the points lie that its value depends on: the inner field's
    /// neighbourhood of `k` points, or for a capped point (nearest point beyond the cap) the cap.
    pub fn reach(&self, q: [f64; 3], k: usize) -> f64 {
        let (near, kth) = self.near.nearest_and_kth(q, k);
        if near > self.max_distance { self.max_distance } else { kth }
    }
}

impl Occupancy for Capped<'_> {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        out.resize(points.len(), OUTSIDE);
        self.idx.clear();
        self.sub.clear();
        // The distances in parallel: on the calling thread they ran while the other core
        // waited for the batch (the tile's query phase runs alone while the other worker waits
        // to encode).
        let (near, cells, cap) = (&self.near, &self.cells, self.max_distance);
        points
            .par_iter()
            .map(|p| cells.as_ref().is_some_and(|c| c.vouch(p)) || near.distance(*p) <= cap)
            .collect_into_vec(&mut self.within);
        for (i, (p, &w)) in points.iter().zip(&self.within).enumerate() {
            if w {
                self.idx.push(i);
                self.sub.push(*p);
            }
        }
        self.capped += (points.len() - self.idx.len()) as u64;
        if !self.sub.is_empty() {
            self.inner.eval_batch(&self.sub, &mut self.vals)?;
            if self.vals.len() != self.sub.len() {
                return Err(MeshError::Occupancy(format!("returned {} values for {} points", self.vals.len(), self.sub.len())));
            }
            for (k, &i) in self.idx.iter().enumerate() {
                out[i] = self.vals[k];
            }
        }
        Ok(())
    }
}

/// The stand-in: `f(x) = min_p |x − p| − r` over the tile's points (a union of balls). It
/// depends on the tile's own points, so it exposes any halo or ownership mistake.
pub struct Balls {
    /// Ball radius in voxels.
    pub radius_voxels: f64,
}

struct BallsField {
    near: Nearest,
    r: f64,
}

impl Occupancy for BallsField {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        out.clear();
        out.extend(points.iter().map(|p| (self.near.distance(*p) - self.r) as f32));
        Ok(())
    }
}

impl TileField for Balls {
    fn build<'a>(
        &'a self,
        plan: &Plan,
        _tile: TileId,
        points: &[[f64; 3]],
        _cache: Option<&std::path::Path>,
    ) -> Result<Box<dyn Occupancy + 'a>, Error> {
        Ok(Box::new(BallsField { near: Nearest::new(points), r: self.radius_voxels * plan.h() }))
    }

    fn describe(&self) -> String {
        format!("balls(r={} h)", self.radius_voxels)
    }

    fn core_secs_per_point(&self) -> f64 {
        // 1M-point block: 15.6 s of tile work on 2 cores (BENCHMARKS.md).
        3e-5
    }
}

/// The learned model: one engine per tile in the tile's model frame
/// `(world − tile centre) / model_unit` (one scale for the whole run).
#[cfg(feature = "model")]
pub struct Learned {
    model: crate::model::net::PpsurfNet,
    net: crate::model::net::NetConfig,
    tta_rounds: usize,
    seed: u64,
    batch: usize,
    /// Encoder block edge and context halo in model units (edge 0: one encoding per tile,
    /// the tile's own points as context).
    block_units: f64,
    block_halo_units: f64,
    /// Context points over which a block is encoded in parts (0: never).
    block_max_points: usize,
    /// Budget of the encoder's convolution buffers (0: unbounded).
    encoder_row_bytes: usize,
    store: std::sync::Mutex<Option<std::sync::Arc<super::blocks::BlockStore>>>,
    /// [`TileField::tile_stage`].
    tile_stage: std::sync::atomic::AtomicBool,
    /// Content hash of the weights file (manifest).
    pub weights_hash: String,
}

#[cfg(feature = "model")]
impl Learned {
    /// Loads weights.
    pub fn load(path: &std::path::Path, tta_rounds: usize, seed: u64, batch: usize) -> Result<Learned, Error> {
        let (model, header) = crate::model::weights::load(path, None, &burn::tensor::Device::flex())?;
        let bytes = std::fs::read(path).map_err(|e| crate::error::ModelError::Other(format!("cannot read {}: {e}", path.display())))?;
        Ok(Learned {
            model,
            net: header.net,
            tta_rounds,
            seed,
            batch,
            block_units: 0.0,
            block_halo_units: 0.0,
            block_max_points: 0,
            encoder_row_bytes: 0,
            store: Default::default(),
            tile_stage: Default::default(),
            weights_hash: format!("{:016x}", super::fnv64(&bytes)),
        })
    }

    /// Encodes in shared blocks of `edge` model units with `halo` units of context
    /// ([`super::blocks`]); an edge of 0 encodes each tile on its own points.
    pub fn with_blocks(mut self, edge: f64, halo: f64) -> Learned {
        self.block_units = edge.max(0.0);
        self.block_halo_units = halo.max(0.0);
        self
    }

    /// Encodes a block whose context (core plus halo, thinned) holds more than `points` points
    /// in parts ([`Learned::block_parts`]; 0: never). This bounds an encode's memory by the
    /// setting rather than by the densest block of the scan; the field changes in those blocks.
    pub fn with_block_cap(mut self, points: usize) -> Learned {
        self.block_max_points = points;
        self
    }

    /// Bounds the encoder's convolution buffers to about `bytes` (0: unbounded); the field
    /// does not depend on it.
    pub fn with_encoder_budget(mut self, bytes: usize) -> Learned {
        self.encoder_row_bytes = bytes;
        self
    }

    /// Encoder passes per round of a block: the training clouds' median size over the
    /// subsample, so that a pass thins a block (already at the training clouds' spacing) as
    /// training thinned a cloud.
    fn classes(&self) -> usize {
        ((super::plan::TRAIN_MEDIAN_POINTS / self.net.subsample as f64).round() as usize).max(1)
    }

    fn block_store(&self) -> Option<std::sync::Arc<super::blocks::BlockStore>> {
        self.store.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The block of a world point.
    fn block_of(&self, plan: &Plan, p: [f64; 3]) -> super::blocks::BlockId {
        let edge = self.block_units * plan.model_unit;
        let o = plan.lattice.origin;
        [0, 1, 2].map(|a| ((p[a] - o[a]) / edge).floor() as i64)
    }

    /// The box block `b` gathers: its core plus the context halo.
    fn block_gather_box(&self, plan: &Plan, b: super::blocks::BlockId) -> ([f64; 3], [f64; 3]) {
        let edge = self.block_units * plan.model_unit;
        let halo = self.block_halo_units * plan.model_unit;
        let o = plan.lattice.origin;
        let lo = [0, 1, 2].map(|a| o[a] + b[a] as f64 * edge);
        (lo.map(|v| v - halo), lo.map(|v| v + edge + halo))
    }

    /// Encodes block `b` into `sink`: its core plus halo from the spill, thinned as tiles are,
    /// in keyed passes; writes the rows of the core's points. A block whose context holds
    /// more than `block_max_points` points is encoded in parts ([`Learned::block_parts`]), so
    /// that no encode grows with the densest block a scan happens to have.
    fn encode_block(
        &self,
        plan: &Plan,
        spill: &super::spill::Spill,
        b: super::blocks::BlockId,
        sink: &mut super::blocks::BlockSink<'_>,
    ) -> Result<(), Error> {
        let (glo, ghi) = self.block_gather_box(plan, b);
        let g = spill.gather(glo, ghi).map_err(|e| crate::error::WriteError::Io { path: spill.path().to_path_buf(), source: e })?;
        let used = super::tile::thin(&g.positions, plan.thin_spacing);
        // An interior block gathers about a million points: what the encoder does not read is
        // dropped before it runs (its buffers peak during the passes).
        drop(g);
        let own: Vec<usize> = (0..used.len()).filter(|&i| self.block_of(plan, used[i]) == b).collect();
        if own.is_empty() {
            return sink.begin(&[], self.net.latent);
        }
        if self.block_max_points == 0 || used.len() <= self.block_max_points {
            let positions: Vec<[f64; 3]> = own.iter().map(|&i| used[i]).collect();
            sink.begin(&positions, self.net.latent)?;
            drop(positions);
            let centre = [0, 1, 2].map(|a| 0.5 * (glo[a] + ghi[a]));
            let (pts, keys) = self.model_points(plan, &used, centre);
            sink.context_points(used.len() as u64);
            drop(used);
            return self.encode_points(pts, keys, &own, tile_hash(b), b, None, sink);
        }
        let n_own = own.len();
        let parts = self.block_parts(plan, b, &used, own.into_iter().map(|i| i as u32).collect());
        sink.parts(parts.len() as u64);
        // The positions first, part by part, then each part's rows as it is encoded.
        let mut positions = Vec::with_capacity(n_own);
        for part in &parts {
            positions.extend(part.own.iter().map(|&i| used[i as usize]));
        }
        debug_assert_eq!(positions.len(), n_own);
        sink.begin(&positions, self.net.latent)?;
        drop(positions);
        for part in &parts {
            if part.own.is_empty() {
                continue;
            }
            // The part's own points first (rows in that order), then the rest of its context.
            let mine: rustc_hash::FxHashSet<u32> = part.own.iter().copied().collect();
            let mut world: Vec<[f64; 3]> = part.own.iter().map(|&i| used[i as usize]).collect();
            world.extend(part.context.iter().filter(|i| !mine.contains(i)).map(|&i| used[i as usize]));
            drop(mine);
            let own_idx: Vec<usize> = (0..part.own.len()).collect();
            let (lo, hi) = part.gather_box;
            let centre = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
            let (pts, keys) = self.model_points(plan, &world, centre);
            sink.context_points(world.len() as u64);
            drop(world);
            let salt = super::fnv64(format!("{b:?}/{}/{:?}", part.depth, part.cell).as_bytes());
            self.encode_points(pts, keys, &own_idx, salt, b, Some((part.depth, part.cell)), sink)?;
        }
        Ok(())
    }

    /// Points in the model frame around `centre`, and their keys (which pass a point is in).
    fn model_points(&self, plan: &Plan, points: &[[f64; 3]], centre: [f64; 3]) -> (Vec<[f32; 3]>, Vec<u64>) {
        (points.iter().map(|p| to_model(*p, centre, plan.model_unit)).collect(), points.iter().map(|p| point_key(*p)).collect())
    }

    /// The rows of the points `own` of `pts` (model frame, `keys` from [`Learned::model_points`]),
    /// encoded with all of `pts` as context, the passes seeded by `salt`, written to `sink` in
    /// `own`'s order (a large core's per-round sums spill beside the block's file).
    #[allow(clippy::too_many_arguments)]
    fn encode_points(
        &self,
        pts: Vec<[f32; 3]>,
        keys: Vec<u64>,
        own: &[usize],
        salt: u64,
        b: super::blocks::BlockId,
        part: Option<(u32, [i64; 3])>,
        sink: &mut super::blocks::BlockSink<'_>,
    ) -> Result<(), Error> {
        use crate::model::engine::Engine;
        let seed = crate::model::knn::mix_seed(self.seed, salt);
        let t = std::time::Instant::now();
        let dir = sink.dir().map(std::path::Path::to_path_buf);
        // The sink's error, kept whole (the encoder's callback returns an `io::Error`).
        let mut failed: Option<Error> = None;
        let r = Engine::keyed_rows_each(
            &self.model,
            &self.net,
            &pts,
            own,
            &keys,
            self.classes(),
            self.tta_rounds,
            seed,
            self.encoder_row_bytes,
            dir.as_deref(),
            &mut |rows| {
                sink.rows(rows).map_err(|e| {
                    failed = Some(e);
                    std::io::Error::other("block sink failed")
                })
            },
        );
        if let Some(e) = failed {
            return Err(e);
        }
        r.map_err(|source| crate::error::WriteError::Io { path: dir.unwrap_or_default(), source })?;
        // The encode is the tile stage's largest allocation and grows with the block's points:
        // its size and the high-water mark after it locate the stage's peak in a `-v` log.
        tracing::debug!(
            block = ?b,
            part = ?part,
            own = own.len(),
            context = pts.len(),
            secs = t.elapsed().as_secs_f64(),
            peak_rss_mb = super::peak_rss_bytes() >> 20,
            "block encoded"
        );
        Ok(())
    }

    /// The parts a block over `block_max_points` is encoded in: the cells of an octree over
    /// its core (a cell over the cap is halved along each axis again, at most
    /// [`MAX_BLOCK_DEPTH`] times), each with its own points and, as context, the points within
    /// the block's halo width around it. The parts depend only on the block's points, so every
    /// tile still gets the same rows for a point; they differ from the undivided block's rows
    /// (smaller context) only in blocks over the cap.
    /// `owned`: the indices in `used` of the block's own points.
    fn block_parts(&self, plan: &Plan, b: super::blocks::BlockId, used: &[[f64; 3]], owned: Vec<u32>) -> Vec<BlockPart> {
        let edge = self.block_units * plan.model_unit;
        let halo = self.block_halo_units * plan.model_unit;
        let o = plan.lattice.origin;
        // The cell of `p` at `depth` (clamped into the block, so that every point of the block
        // has exactly one cell at every depth whatever the rounding).
        let cell_of = |p: [f64; 3], depth: u32| -> [i64; 3] {
            let n = 1i64 << depth;
            let e = edge / n as f64;
            [0, 1, 2].map(|a| (((p[a] - o[a]) / e).floor() as i64).clamp(b[a] * n, b[a] * n + n - 1))
        };
        let mut parts = Vec::new();
        // (depth, cell, own points, context points): depth-first in child order.
        let mut stack: Vec<(u32, [i64; 3], Vec<u32>)> = vec![(0, b, owned)];
        while let Some((depth, cell, own)) = stack.pop() {
            let e = edge / (1i64 << depth) as f64;
            let lo = [0, 1, 2].map(|a| o[a] + cell[a] as f64 * e - halo);
            let hi = [0, 1, 2].map(|a| o[a] + (cell[a] + 1) as f64 * e + halo);
            let context: Vec<u32> = (0..used.len() as u32)
                .filter(|&i| {
                    let p = used[i as usize];
                    (0..3).all(|a| p[a] >= lo[a] && p[a] < hi[a])
                })
                .collect();
            if context.len() > self.block_max_points && depth < MAX_BLOCK_DEPTH {
                drop(context);
                let mut children: Vec<([i64; 3], Vec<u32>)> =
                    (0..8).map(|k: i64| ([0, 1, 2].map(|a| 2 * cell[a] + ((k >> a) & 1)), Vec::new())).collect();
                for &i in &own {
                    let c = cell_of(used[i as usize], depth + 1);
                    let k = (0..3).map(|a| ((c[a] - 2 * cell[a]) as usize) << a).sum::<usize>();
                    children[k].1.push(i);
                }
                // Popped in child order.
                for (c, own) in children.into_iter().rev() {
                    stack.push((depth + 1, c, own));
                }
                continue;
            }
            if context.len() > self.block_max_points {
                tracing::warn!(
                    block = ?b,
                    cell = ?cell,
                    context = context.len(),
                    cap = self.block_max_points,
                    "an encoder block part is over model.block_max_points at the finest division; encoded as it is"
                );
            }
            parts.push(BlockPart { depth, cell, own, context, gather_box: (lo, hi) });
        }
        parts
    }

    /// The network's largest neighbourhood (points).
    pub fn max_neighbours(&self) -> usize {
        self.net.k_decoder.max(self.net.k_patch)
    }
}

/// Times a block over `model.block_max_points` may be halved along each axis (cells of an
/// eighth of its edge): past that the halo is most of a part's context.
pub const MAX_BLOCK_DEPTH: u32 = 3;

/// One part of a divided encoder block ([`Learned::block_parts`]).
#[cfg(feature = "model")]
struct BlockPart {
    depth: u32,
    cell: [i64; 3],
    /// Indices of the part's own points and of its context (own included).
    own: Vec<u32>,
    context: Vec<u32>,
    gather_box: ([f64; 3], [f64; 3]),
}

#[cfg(feature = "model")]
struct LearnedField {
    engine: crate::model::engine::Engine,
    centre: [f64; 3],
    unit: f64,
    batch: usize,
    buf: Vec<[f32; 3]>,
}

#[cfg(feature = "model")]
impl Occupancy for LearnedField {
    fn eval_batch(&mut self, points: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
        self.buf.clear();
        let (c, u) = (self.centre, self.unit);
        self.buf.extend(points.iter().map(|p| to_model(*p, c, u)));
        self.engine.occupancy(&self.buf, out, self.batch);
        Ok(())
    }
}

/// World → tile model frame: the one place where world `f64` becomes tile-local `f32`.
#[inline]
pub fn to_model(p: [f64; 3], centre: [f64; 3], unit: f64) -> [f32; 3] {
    [0, 1, 2].map(|a| ((p[a] - centre[a]) / unit) as f32)
}

#[cfg(feature = "model")]
impl TileField for Learned {
    fn build<'a>(
        &'a self,
        plan: &Plan,
        tile: TileId,
        points: &[[f64; 3]],
        cache: Option<&std::path::Path>,
    ) -> Result<Box<dyn Occupancy + 'a>, Error> {
        use crate::model::engine::Engine;
        let centre = plan.centre(tile);
        let unit = plan.model_unit;
        if self.block_units > 0.0 {
            let store = self
                .block_store()
                .ok_or_else(|| MeshError::Occupancy("encoder blocks need a work directory (TileField::attach)".into()))?;
            // Each point takes its row from the block that owns it; a point the block thinned
            // differently (one at the very edge of this tile's gather box, whose thinning cell
            // the tile saw only in part) is left out.
            //
            // No block is held whole (blocks are tens of MB; a tile's gather box meets up to
            // eight of them, and holding them all at once set the stitch's peak): the rows are
            // streamed block by block from the blocks' files into the points' own order, then
            // the points no block encoded are squeezed out. Missing blocks are encoded first,
            // before the tile's rows exist: an interior tile's rows (27 MB on the 10M block) were
            // otherwise held through the encode of its last block, the tile stage's peak.
            let width = self.net.latent;
            let ids: Vec<super::blocks::BlockId> = points.iter().map(|p| self.block_of(plan, *p)).collect();
            let mut order: Vec<super::blocks::BlockId> = Vec::new();
            let mut seen: rustc_hash::FxHashSet<super::blocks::BlockId> = Default::default();
            for &b in &ids {
                if seen.insert(b) {
                    order.push(b);
                }
            }
            // The file name carries the content of the points the block reads, so a changed
            // input is encoded again.
            let content = |b| {
                let (glo, ghi) = self.block_gather_box(plan, b);
                store.spill.content_key(glo, ghi)
            };
            for &b in &order {
                store.ensure(b, || content(b), |sink| self.encode_block(plan, &store.spill, b, sink))?;
            }
            // From here to the tile's end no encode runs beside it (in the tile stage): its
            // rows, evaluations and results and another block's encode buffers were the
            // stage's peak together.
            if self.tile_stage.load(std::sync::atomic::Ordering::Relaxed) {
                store.begin_queries();
            }
            let mut rows = vec![0f32; points.len() * width];
            let mut found = vec![false; points.len()];
            let mut want = super::blocks::Wanted::default();
            for b in order {
                want.clear();
                for (i, p) in points.iter().enumerate() {
                    if ids[i] == b {
                        want.push(*p, i as u32);
                    }
                }
                let mut fill = super::blocks::Fill { values: &mut rows, found: &mut found, width };
                store.fill(b, || content(b), |sink| self.encode_block(plan, &store.spill, b, sink), &want, &mut fill)?;
            }
            let mut pts = Vec::with_capacity(points.len());
            for (i, p) in points.iter().enumerate() {
                if found[i] {
                    let j = pts.len();
                    rows.copy_within(i * width..(i + 1) * width, j * width);
                    pts.push(to_model(*p, centre, unit));
                }
            }
            rows.truncate(pts.len() * width);
            let engine = Engine::from_projected(&self.model, &self.net, pts, rows)
                .ok_or_else(|| MeshError::Occupancy("encoder block rows do not fit the network".into()))?;
            return Ok(Box::new(LearnedField { engine, centre, unit, batch: self.batch, buf: Vec::new() }));
        }
        let pts: Vec<[f32; 3]> = points.iter().map(|p| to_model(*p, centre, unit)).collect();
        let cached = cache
            .and_then(|c| std::fs::read(c).ok())
            .and_then(|b| zstd::decode_all(&b[..]).ok())
            .map(|raw| raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect::<Vec<f32>>());
        let engine = match cached.and_then(|rows| Engine::from_projected(&self.model, &self.net, pts.clone(), rows)) {
            Some(e) => e,
            None => {
                let seed = crate::model::knn::mix_seed(self.seed, tile_hash(tile));
                let e = Engine::new(&self.model, &self.net, pts, self.tta_rounds, seed);
                if let Some(c) = cache {
                    let raw: Vec<u8> = e.projected_rows().iter().flat_map(|v| v.to_le_bytes()).collect();
                    let packed = zstd::bulk::compress(&raw, 1).map_err(|e| crate::error::ModelError::Other(format!("zstd: {e}")))?;
                    crate::io::atomic_write(c, &packed)?;
                }
                e
            }
        };
        Ok(Box::new(LearnedField { engine, centre, unit, batch: self.batch, buf: Vec::new() }))
    }

    fn describe(&self) -> String {
        let blocks = match (self.block_units > 0.0, self.block_max_points) {
            (false, _) => String::new(),
            (true, 0) => format!(", blocks={}+{}", self.block_units, self.block_halo_units),
            (true, cap) => format!(", blocks={}+{} (parts over {cap})", self.block_units, self.block_halo_units),
        };
        format!("ppsurf(weights={}, tta={}, seed={}{blocks})", self.weights_hash, self.tta_rounds, self.seed)
    }

    fn context_box(&self, plan: &Plan, lo: [f64; 3], hi: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        if self.block_units <= 0.0 {
            return (lo, hi);
        }
        // The latents of the tile's points come from the blocks that own them, which read their
        // own halos.
        let (a, b) = (self.block_of(plan, lo), self.block_of(plan, hi));
        (self.block_gather_box(plan, a).0, self.block_gather_box(plan, b).1)
    }

    fn attach(&self, dir: &std::path::Path) -> Result<(), Error> {
        if self.block_units <= 0.0 {
            return Ok(());
        }
        let spill = super::spill::Spill::open(&super::spill_path(dir), &super::spill_index_path(dir)).ok_or_else(|| {
            crate::error::ReadError::BadData {
                path: super::spill_path(dir),
                what: "the spill is missing or incomplete; rerun `plan`".into(),
            }
        })?;
        // One directory per field description: blocks of other weights or settings are not reused.
        let sub = format!("blocks_{:016x}", super::fnv64(self.describe().as_bytes()));
        let store = super::blocks::BlockStore::new(spill, dir.join(sub));
        *self.store.lock().unwrap_or_else(|e| e.into_inner()) = Some(std::sync::Arc::new(store));
        Ok(())
    }

    fn block_stats(&self) -> Option<super::blocks::BlockStats> {
        self.block_store().map(|s| s.stats())
    }

    fn tile_stage(&self, on: bool) {
        self.tile_stage.store(on, std::sync::atomic::Ordering::Relaxed);
    }

    fn tile_done(&self) {
        if let Some(s) = self.block_store() {
            s.end_queries();
        }
    }

    fn neighbours(&self) -> usize {
        self.max_neighbours()
    }

    fn core_secs_per_point(&self) -> f64 {
        // cpu profile, 10 TTA rounds, fused kernels, encoder blocks 4 + 1, thin ratio 2: 196 s
        // on 2 cores for the 1M-point block (BENCHMARKS.md), scaled by the TTA rounds (the
        // encoder's share).
        3.9e-4 * (self.tta_rounds.max(1) as f64 / 10.0).max(0.5)
    }
}

/// A stable 64-bit key of a world point (its coordinates' bits): the same in every gather.
pub fn point_key(p: [f64; 3]) -> u64 {
    // On the stack: this runs once per point of every encoder block.
    let mut bytes = [0u8; 24];
    for (c, v) in bytes.chunks_exact_mut(8).zip(p) {
        c.copy_from_slice(&v.to_bits().to_le_bytes());
    }
    super::fnv64(&bytes)
}

/// A stable 64-bit id of a tile (seeds its encoder subsampling).
pub fn tile_hash(t: TileId) -> u64 {
    let bytes: Vec<u8> = t.iter().flat_map(|v| v.to_le_bytes()).collect();
    super::fnv64(&bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A query the cap cells vouch for has a point within the cap (by brute force, with room
    /// to spare), and near the points most queries are vouched for.
    #[test]
    fn cap_cells_vouch_only_within_the_cap() {
        let mut rng = crate::model::knn::Rng(31);
        let pts: Vec<[f64; 3]> = (0..2000).map(|_| [rng.f64() * 10.0 + 5e5, rng.f64() * 10.0 - 3e6, rng.f64() * 0.2]).collect();
        for cap in [0.05, 0.3, 1.7] {
            let cells = CapCells::new(&pts, cap).unwrap();
            let (mut vouched, mut near) = (0, 0);
            for _ in 0..4000 {
                let q = [rng.f64() * 12.0 - 1.0 + 5e5, rng.f64() * 12.0 - 1.0 - 3e6, rng.f64() * 4.0 - 2.0];
                let d = pts.iter().map(|p| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>()).fold(f64::INFINITY, f64::min).sqrt();
                if cells.vouch(&q) {
                    vouched += 1;
                    assert!(d <= 0.98 * cap, "cap {cap}: vouched for {q:?} at {d}");
                }
                near += usize::from(d <= 0.25 * cap);
            }
            assert!(vouched >= near, "cap {cap}: {vouched} vouched, {near} within a quarter cap");
        }
        assert!(CapCells::new(&pts, 0.0).is_none() && CapCells::new(&pts, f64::INFINITY).is_none());
    }

    #[test]
    fn cap_answers_far_points_without_the_inner_field() {
        struct Count(u64);
        impl Occupancy for Count {
            fn eval_batch(&mut self, p: &[[f64; 3]], out: &mut Vec<f32>) -> Result<(), MeshError> {
                self.0 += p.len() as u64;
                out.clear();
                out.resize(p.len(), -1.0);
                Ok(())
            }
        }
        let pts = [[0.0; 3]];
        let mut c = Capped::new(Box::new(Count(0)), &pts, 1.0);
        let mut out = Vec::new();
        c.eval_batch(&[[0.5, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.9, 0.0]], &mut out).unwrap();
        assert_eq!(out, vec![-1.0, OUTSIDE, -1.0]);
        assert_eq!(c.capped, 1);
    }
}
