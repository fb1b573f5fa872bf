//! The plan of a run: the global lattice (voxel `h`), the tile grid snapped to it, halos, the
//! model frame and the thinning spacing. Everything here depends on the data (bounds, spacing)
//! and the configuration only, never on the tile size for the lattice, so every tiling of one
//! input samples exactly the same lattice points.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::{Deserialize, Serialize};

use crate::mesh::Lattice;

/// A tile: its position in the tile grid.
pub type TileId = [i64; 3];

/// Median spacing of the training clouds in the model frame (unit-cube objects), measured with
/// `cargo run --release --example train_spacing` over 64 generated samples (BENCHMARKS.md).
/// Tiles are scaled so that their operating spacing lands here: the network is not
/// scale-invariant.
pub const TRAIN_MEDIAN_SPACING: f64 = 0.0136;

/// Median point count of the training clouds (same measurement). Training encodes a fixed-size
/// subsample of each cloud, so this over the profile's subsample size is how much training
/// thinned a cloud at that spacing.
pub const TRAIN_MEDIAN_POINTS: f64 = 10_581.0;

/// Everything the tiles, the stitch and the manifest agree on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// The global lattice.
    pub lattice: Lattice,
    /// Median nearest-neighbour spacing of the input (measured on sample cells).
    pub spacing: f64,
    /// Lattice points per tile edge.
    pub tile_cells: i64,
    /// Lattice index where the tile grid starts (per axis): the data's low corner minus the
    /// growth reach, so a tile as large as the data holds all of its surface.
    pub grid_start: [i64; 3],
    /// Lattice points beyond its core that a tile evaluates only to steer its growth (values
    /// kept by the owner alone).
    pub margin_cells: i64,
    /// Seed cells: those holding points, dilated by this many cells.
    pub seed_dilation_cells: i64,
    /// Halo width around each tile core (world units).
    pub halo: f64,
    /// World length of one model-frame unit (`R · h`).
    pub model_unit: f64,
    /// Tiles are thinned to this minimum spacing (world units; 0 = no thinning).
    pub thin_spacing: f64,
    /// Lattice points farther than this from every input point are outside, unevaluated.
    pub max_distance: f64,
    /// Data bounds of the kept points.
    pub bounds: ([f64; 3], [f64; 3]),
    /// Tiles whose core holds input points, sorted.
    pub tiles: Vec<TileId>,
    /// Core points per tile (same order), before thinning.
    pub tile_points: Vec<u64>,
    /// Grid tiles split for their point budget: grid tile → sub-tiles per axis (a power of
    /// two), sorted by tile.
    #[serde(default)]
    pub splits: Vec<(TileId, i64)>,
    /// Tile ids count in 1 / this of a grid tile (the largest split; 1 = nothing split, and a
    /// tile id is its grid position).
    #[serde(default = "one")]
    pub split_scale: i64,
}

fn one() -> i64 {
    1
}

/// Inputs of the plan that come from the configuration.
#[derive(Debug, Clone, Copy)]
pub struct PlanParams {
    /// Requested tile edge.
    pub tile_size: f64,
    /// Requested voxel size (0 = from the spacing).
    pub voxel_size: f64,
    /// `h` = this × the median spacing when derived.
    pub voxel_spacing_ratio: f64,
    /// Tiles are thinned to `h` / this, the spacing the model frame maps to the training one.
    pub thin_ratio: f64,
    /// Growth stops this many voxels from the nearest input point.
    pub max_distance_voxels: f64,
    /// Extra halo beyond what growth and neighbourhoods need (fraction of the tile edge).
    pub halo_fraction: f64,
    /// Steering margin in voxels (0 = owners only; the stitch repairs the rest).
    pub margin_voxels: u32,
    /// Seed dilation in cells.
    pub seed_dilation_cells: u32,
    /// Largest neighbourhood of the network (points).
    pub max_neighbours: usize,
}

impl PlanParams {
    /// The plan inputs of a tiling configuration.
    pub fn from_config(t: &crate::config::TilingConfig, max_neighbours: usize) -> PlanParams {
        PlanParams {
            tile_size: t.tile_size,
            voxel_size: t.voxel_size,
            voxel_spacing_ratio: t.voxel_spacing_ratio,
            thin_ratio: t.thin_ratio,
            max_distance_voxels: t.max_distance_voxels,
            halo_fraction: t.halo_fraction,
            margin_voxels: t.margin_voxels,
            seed_dilation_cells: t.seed_dilation_cells,
            max_neighbours,
        }
    }
}

impl Plan {
    /// The part of the plan a tile's result depends on: without the tile list, the bounds and
    /// the measured spacing (whose effects are in the lattice, grid start and halo), so adding
    /// points far away does not invalidate a tile.
    pub fn tile_invariant(&self) -> Plan {
        // The splits stay out too: a tile's own extent is in its record's key.
        Plan { tiles: Vec::new(), tile_points: Vec::new(), splits: Vec::new(), bounds: ([0.0; 3], [0.0; 3]), spacing: 0.0, ..self.clone() }
    }

    /// Derives the lattice, tile size and halo from the data bounds and spacing.
    pub fn new(bounds: ([f64; 3], [f64; 3]), spacing: f64, p: &PlanParams) -> Plan {
        let spacing = if spacing.is_finite() && spacing > 0.0 { spacing } else { 1e-3 };
        let h = if p.voxel_size > 0.0 { p.voxel_size } else { p.voxel_spacing_ratio * spacing };
        // The origin depends only on the bounds and h: one lattice for every tiling.
        let origin = bounds.0.map(|v| origin_of(v, h));
        let tile_cells = ((p.tile_size / h).round() as i64).max(1);
        let thin_spacing = h / p.thin_ratio;
        // Neighbourhood radius at the operating density: k points on a surface within a disc
        // of radius sqrt(k / π) spacings, with slack for uneven sampling.
        let knn_radius = 1.5 * thin_spacing.max(spacing) * (p.max_neighbours as f64 / std::f64::consts::PI).sqrt();
        let margin = p.margin_voxels as f64;
        // The halo covers what the tile evaluates (core + margin + one probe cell) plus the
        // network's neighbourhoods there. A point the tile evaluates may lie up to the distance
        // cap from every input point (a filled scan shadow), and its neighbourhood then reaches
        // that far before it starts: with the cap in the halo, a tile sees every neighbour of
        // every point it evaluates, so neighbouring tiles compute the same value there.
        let growth = (margin + p.seed_dilation_cells as f64 + 3.0) * h;
        let reach = (p.max_distance_voxels.ceil() as i64) + 2;
        let grid_start = bounds.0.map(|v| ((v - origin_of(v, h)) / h).floor() as i64 - reach);
        let halo = (growth + p.max_distance_voxels * h + knn_radius).max(p.halo_fraction * tile_cells as f64 * h);
        Plan {
            lattice: Lattice { origin, h },
            spacing,
            tile_cells,
            grid_start,
            margin_cells: p.margin_voxels as i64,
            seed_dilation_cells: p.seed_dilation_cells as i64,
            halo,
            model_unit: h / (p.thin_ratio * TRAIN_MEDIAN_SPACING),
            thin_spacing,
            max_distance: p.max_distance_voxels * h,
            bounds,
            tiles: Vec::new(),
            tile_points: Vec::new(),
            splits: Vec::new(),
            split_scale: 1,
        }
    }

    /// Voxel size.
    pub fn h(&self) -> f64 {
        self.lattice.h
    }

    /// The tile that owns a lattice point.
    #[inline]
    pub fn owner(&self, p: [i64; 3]) -> TileId {
        let g = [0, 1, 2].map(|a| (p[a] - self.grid_start[a]).div_euclid(self.tile_cells));
        if self.split_scale == 1 {
            return g;
        }
        let s = self.split_of(g);
        let step = self.split_scale / s;
        // Sub-tile `i` of a split holds offsets `o` with `i·cells ≤ o·s < (i + 1)·cells`.
        [0, 1, 2].map(|a| {
            let o = p[a] - self.grid_start[a] - g[a] * self.tile_cells;
            g[a] * self.split_scale + (o * s).div_euclid(self.tile_cells) * step
        })
    }

    /// Sub-tiles per axis of a grid tile (1 = not split).
    fn split_of(&self, grid: TileId) -> i64 {
        self.splits.binary_search_by(|e| e.0.cmp(&grid)).map_or(1, |i| self.splits[i].1)
    }

    /// The grid tile a tile id lies in.
    fn grid_of(&self, t: TileId) -> TileId {
        t.map(|v| v.div_euclid(self.split_scale))
    }

    /// The tile holding an id on the fine grid of `split_scale` (ids between tiles are not
    /// tiles; this is what range scans over ids map through).
    pub fn canonical(&self, t: TileId) -> TileId {
        if self.split_scale == 1 {
            return t;
        }
        let g = self.grid_of(t);
        let step = self.split_scale / self.split_of(g);
        [0, 1, 2].map(|a| g[a] * self.split_scale + (t[a] - g[a] * self.split_scale).div_euclid(step) * step)
    }

    /// Splits grid tiles into `s³` sub-tiles each (`s` a power of two, at most the tile's
    /// lattice points per edge), rescaling every tile id; the tile list must be assigned again.
    pub fn set_splits(&mut self, mut splits: Vec<(TileId, i64)>) {
        splits.retain(|e| e.1 > 1);
        splits.sort_unstable();
        splits.dedup_by_key(|e| e.0);
        for e in &mut splits {
            e.1 = e.1.min(self.tile_cells).max(1);
            assert!(e.1.count_ones() == 1, "split factors are powers of two");
        }
        self.split_scale = splits.iter().map(|e| e.1).max().unwrap_or(1);
        self.splits = splits;
        self.tiles.clear();
        self.tile_points.clear();
    }

    /// Every tile whose core holds a lattice point of the box `lo ..= hi` (inclusive), in id
    /// order, into `out` (cleared first).
    pub fn tiles_in_box(&self, lo: [i64; 3], hi: [i64; 3], out: &mut Vec<TileId>) {
        out.clear();
        let gl = [0, 1, 2].map(|a| (lo[a] - self.grid_start[a]).div_euclid(self.tile_cells));
        let gh = [0, 1, 2].map(|a| (hi[a] - self.grid_start[a]).div_euclid(self.tile_cells));
        let tc = self.tile_cells;
        for gx in gl[0]..=gh[0] {
            for gy in gl[1]..=gh[1] {
                for gz in gl[2]..=gh[2] {
                    let g = [gx, gy, gz];
                    let s = if self.split_scale == 1 { 1 } else { self.split_of(g) };
                    let step = self.split_scale / s;
                    // Sub-tile index range of the box clipped to this grid tile, per axis.
                    let r = [0, 1, 2].map(|a| {
                        let base = g[a] * tc + self.grid_start[a];
                        let (ol, oh) = ((lo[a] - base).max(0), (hi[a] - base).min(tc - 1));
                        ((ol * s).div_euclid(tc), (oh * s).div_euclid(tc))
                    });
                    for i in r[0].0..=r[0].1 {
                        for j in r[1].0..=r[1].1 {
                            for k in r[2].0..=r[2].1 {
                                out.push([
                                    g[0] * self.split_scale + i * step,
                                    g[1] * self.split_scale + j * step,
                                    g[2] * self.split_scale + k * step,
                                ]);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Lattice points per edge of a tile's core (the smallest axis).
    pub fn core_cells(&self, t: TileId) -> i64 {
        let (lo, hi) = self.core(t);
        (0..3).map(|a| hi[a] - lo[a] + 1).min().unwrap_or(1)
    }

    /// The grid tile of a tile id and its sub-tiles per axis.
    pub fn split_parts(&self, t: TileId) -> (TileId, i64) {
        let g = self.grid_of(t);
        (g, self.split_of(g))
    }

    /// The tile whose core holds a world point (owner of its cell's lower corner).
    #[inline]
    pub fn tile_of(&self, w: [f64; 3]) -> TileId {
        self.owner(self.lattice.cell_of(w))
    }

    /// Inclusive range of lattice points a tile owns.
    pub fn core(&self, t: TileId) -> ([i64; 3], [i64; 3]) {
        if self.split_scale == 1 {
            let lo = [0, 1, 2].map(|a| t[a] * self.tile_cells + self.grid_start[a]);
            return (lo, lo.map(|v| v + self.tile_cells - 1));
        }
        let g = self.grid_of(t);
        let s = self.split_of(g);
        let step = self.split_scale / s;
        let (mut lo, mut hi) = ([0i64; 3], [0i64; 3]);
        for a in 0..3 {
            let i = (t[a] - g[a] * self.split_scale) / step;
            let base = g[a] * self.tile_cells + self.grid_start[a];
            // ceil(i·cells / s): the first offset of sub-tile i (see `owner`).
            let first = |i: i64| (i * self.tile_cells + s - 1).div_euclid(s);
            lo[a] = base + first(i);
            hi[a] = base + first(i + 1) - 1;
        }
        (lo, hi)
    }

    /// World box of a tile's core (lattice points `lo ..= hi + 1`, so cells tile space).
    pub fn core_box(&self, t: TileId) -> ([f64; 3], [f64; 3]) {
        let (lo, hi) = self.core(t);
        (self.lattice.world(lo), self.lattice.world(hi.map(|v| v + 1)))
    }

    /// World box of a tile's core plus halo: the points a tile sees.
    pub fn gather_box(&self, t: TileId) -> ([f64; 3], [f64; 3]) {
        let (lo, hi) = self.core_box(t);
        (lo.map(|v| v - self.halo), hi.map(|v| v + self.halo))
    }

    /// Centre of a tile's core: the origin of its model frame.
    pub fn centre(&self, t: TileId) -> [f64; 3] {
        let (lo, hi) = self.core_box(t);
        [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]))
    }

    /// The snapped tile edge.
    pub fn tile_size(&self) -> f64 {
        self.tile_cells as f64 * self.lattice.h
    }
}

/// The lattice origin for a low bound: a multiple of `h`, one voxel below.
fn origin_of(v: f64, h: f64) -> f64 {
    ((v / h).floor() - 1.0) * h
}

/// Median nearest-neighbour distance among `points`, ignoring exact duplicates. `NaN` when
/// fewer than two distinct points.
pub fn median_spacing(points: &[[f64; 3]]) -> f64 {
    if points.len() < 2 {
        return f64::NAN;
    }
    let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(points) else { return f64::NAN };
    let k = std::num::NonZero::new(4.min(points.len())).expect("k > 0");
    let mut d: Vec<f64> = points
        .iter()
        .filter_map(|p| {
            let res = tree.query(p).nearest_n::<SquaredEuclidean<f64>>(k).execute();
            res.iter().map(|r| r.distance).find(|&d| d > 0.0).map(f64::sqrt)
        })
        .collect();
    if d.is_empty() {
        return f64::NAN;
    }
    let m = d.len() / 2;
    d.select_nth_unstable_by(m, f64::total_cmp);
    d[m]
}

/// Plan parameters of the unit tests: tile edge `tile`, a halo sized for `max_neighbours`.
#[cfg(test)]
pub(crate) fn test_params(tile: f64, max_neighbours: usize) -> PlanParams {
    PlanParams {
        tile_size: tile,
        voxel_size: 0.0,
        voxel_spacing_ratio: 4.0,
        thin_ratio: 4.0,
        max_distance_voxels: 6.0,
        halo_fraction: 0.05,
        margin_voxels: 2,
        seed_dilation_cells: 1,
        max_neighbours,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(tile: f64) -> PlanParams {
        test_params(tile, 32)
    }

    #[test]
    fn lattice_does_not_depend_on_tile_size() {
        let b = ([10.3, -2.0, 5.0], [20.0, 3.0, 9.0]);
        let a = Plan::new(b, 0.01, &params(0.5));
        let c = Plan::new(b, 0.01, &params(2.0));
        assert_eq!(a.lattice, c.lattice);
        assert_eq!(a.tile_cells, 13); // 0.5 / 0.04 = 12.5 rounds to 13
        assert_eq!(c.tile_cells, 50);
    }

    #[test]
    fn owner_partitions_lattice_points() {
        let p = Plan::new(([0.0; 3], [1.0; 3]), 0.01, &params(0.2));
        for x in -20..20 {
            let t = p.owner([x, 0, 0]);
            let (lo, hi) = p.core(t);
            assert!(lo[0] <= x && x <= hi[0]);
        }
    }

    #[test]
    fn split_tiles_partition_their_grid_tile() {
        let mut p = Plan::new(([0.0; 3], [1.0; 3]), 0.01, &params(0.22)); // 6 lattice points per edge
        assert_eq!(p.tile_cells, 6);
        let g = p.owner([0, 0, 0]);
        let next = [g[0] + 1, g[1], g[2]];
        p.set_splits(vec![(g, 4), (next, 2)]);
        assert_eq!(p.split_scale, 4);
        let mut seen = std::collections::BTreeMap::new();
        for x in -20..20 {
            for y in -8..8 {
                let t = p.owner([x, y, 3]);
                assert_eq!(p.canonical(t), t, "owner ids are tiles");
                let (lo, hi) = p.core(t);
                assert!(
                    lo[0] <= x && x <= hi[0] && lo[1] <= y && y <= hi[1] && lo[2] <= 3 && 3 <= hi[2],
                    "{x} {y} in {t:?}: {lo:?}..{hi:?}"
                );
                *seen.entry(t).or_insert(0) += 1;
            }
        }
        // Sub-tiles of the 4-way split hold 1 or 2 of the 6 lattice points per axis.
        let (lo, hi) = p.core([g[0] * 4 + 1, g[1] * 4, g[2] * 4]);
        assert!((1..=2).contains(&(hi[0] - lo[0] + 1)));
        // The box scan finds exactly the owners of the box's points.
        let mut got = Vec::new();
        p.tiles_in_box([-3, -2, 0], [9, 4, 5], &mut got);
        let mut want = std::collections::BTreeSet::new();
        for x in -3..=9 {
            for y in -2..=4 {
                for z in 0..=5 {
                    want.insert(p.owner([x, y, z]));
                }
            }
        }
        assert_eq!(got.iter().copied().collect::<std::collections::BTreeSet<_>>(), want);
        assert_eq!(got.len(), want.len(), "no tile twice");
        // An id between tiles maps to the tile that holds it.
        let (gn, s) = p.split_parts([next[0] * 4 + 3, next[1] * 4, next[2] * 4]);
        assert_eq!((gn, s), (next, 2));
        assert_eq!(p.canonical([next[0] * 4 + 3, next[1] * 4 + 1, next[2] * 4]), [next[0] * 4 + 2, next[1] * 4, next[2] * 4]);
    }

    #[test]
    fn spacing_of_a_grid() {
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                pts.push([i as f64 * 0.1, j as f64 * 0.1, 0.0]);
                pts.push([i as f64 * 0.1, j as f64 * 0.1, 0.0]); // duplicates are ignored
            }
        }
        assert!((median_spacing(&pts) - 0.1).abs() < 1e-12);
    }
}
