//! Stitch: merge the tiles' owned values, grown cells and refined edges on the global lattice,
//! restore the closure invariant where a surface left a tile's reach (repair waves: the missing
//! lattice points are evaluated by their owners, at most `max_repair_waves` waves, the rest
//! capped as outside and counted), refine the edges no owner refined yet (again by the owner of
//! the edge's lower end), then marching cubes with vertices keyed by global lattice edge — a
//! seam is an exact key match, never a geometric weld.

use std::collections::BTreeMap;

use rustc_hash::FxHashMap;
use serde::Serialize;

use super::field::TileField;
use super::plan::{Plan, TileId};
use super::spill::Spill;
use super::tile::{LoadedTile, TileResult, TileStats, load};
use crate::error::{Error, MeshError};
use crate::mesh::grow::{
    EDGE_EPS, EdgeKey, EdgeVertex, GrowConfig, GrowRules, GrowStats, GrownField, OUTSIDE, assemble, grow_core, polygonise, refine,
};
use crate::mesh::{Occupancy, TriMesh};

/// Counters of the stitch.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StitchStats {
    /// Lattice points no owner evaluated, taken from a neighbour's margin.
    pub margin_filled: u64,
    /// Seam samples: lattice points evaluated both by their owner and by a neighbour's margin.
    pub seam_samples: u64,
    /// Of those, where the two disagree on inside/outside.
    pub seam_disagreements: u64,
    /// Largest disagreement fraction of one tile pair.
    pub worst_seam_disagreement: f64,
    /// Tile pairs disagreeing on more than 1 % of at least 20 samples.
    pub seams_failed: u64,
    /// Lattice points evaluated by repair waves (each by its owner).
    pub repair_evaluations: u64,
    /// Repair waves that evaluated something.
    pub repair_waves: u64,
    /// Lattice points capped as outside after the last repair wave.
    pub capped_after_repair: u64,
    /// Lattice points owned by failed tiles, set outside (`--allow-partial`: the holes).
    pub failed_tile_points: u64,
    /// Edge vertices refined at the stitch (no owner had refined them).
    pub refined_at_stitch: u64,
    /// Edge vertices placed by linear interpolation (the owner's own signs disagreed).
    pub linear_vertices: u64,
    /// Tile loads for repairs and refinement.
    pub tile_loads: u64,
    /// Lattice points in the final field.
    pub lattice_points: u64,
    /// Complete cells.
    pub cells: u64,
    /// Small components removed.
    pub removed_components: u64,
    /// Seconds.
    pub secs: f64,
}

/// Loads owner tiles on demand, keeping the most recent few (their fields can be large).
struct Owners<'a> {
    plan: &'a Plan,
    spill: &'a Spill,
    field: &'a dyn TileField,
    cache: Vec<(TileId, LoadedTile<'a>)>,
    capacity: usize,
    loads: u64,
    state_of: &'a dyn Fn(TileId) -> Option<std::path::PathBuf>,
}

impl<'a> Owners<'a> {
    fn get(&mut self, t: TileId) -> Result<&mut LoadedTile<'a>, Error> {
        if let Some(i) = self.cache.iter().position(|(id, _)| *id == t) {
            let e = self.cache.remove(i);
            self.cache.push(e);
        } else {
            if self.cache.len() >= self.capacity.max(1) {
                self.cache.remove(0);
            }
            let state = (self.state_of)(t);
            let lt = load(self.plan, self.spill, self.field, t, state.as_deref())?;
            self.loads += 1;
            self.cache.push((t, lt));
        }
        Ok(&mut self.cache.last_mut().expect("just pushed").1)
    }
}

/// Stitch settings.
#[derive(Debug, Clone)]
pub struct StitchConfig {
    /// Growth settings (refinement, batch, cap, small components).
    pub grow: GrowConfig,
    /// Repair waves before the remaining missing points are capped as outside.
    pub max_repair_waves: u64,
    /// Owner tiles kept loaded.
    pub cached_tiles: usize,
    /// Tiles that failed (`--allow-partial`): their lattice points are outside, unevaluated.
    pub failed: std::collections::BTreeSet<TileId>,
}

/// Merges the tiles' results and meshes them. Results are read through `load`, one tile at a
/// time and twice (owned values, cells and edges first; margin values after every owner is in),
/// so the stitch never holds more than one tile file besides the merged field. Returns the mesh,
/// the stitch counters and the sum of the tiles' own counters.
pub fn stitch(
    plan: &Plan,
    spill: &Spill,
    field: &dyn TileField,
    ids: &[TileId],
    load_result: &dyn Fn(TileId) -> Result<TileResult, Error>,
    cfg: &StitchConfig,
    state_of: &dyn Fn(TileId) -> Option<std::path::PathBuf>,
) -> Result<(TriMesh, StitchStats, TileStats), Error> {
    let t0 = std::time::Instant::now();
    let lattice = plan.lattice;
    let mut g = GrownField::new(lattice, None);
    let mut edge_t: FxHashMap<EdgeKey, f64> = FxHashMap::default();
    // Tile order, so that where margin values fill a point (first tile wins) the choice does not
    // depend on the order the tiles finished in.
    let mut ids = ids.to_vec();
    ids.sort_unstable();
    let mut totals = TileStats::default();
    for &t in &ids {
        let r = load_result(t)?;
        for &(p, v) in &r.values {
            g.field.set(p, v);
        }
        for &c in &r.cells {
            g.cells.insert(c);
        }
        edge_t.extend(r.edges);
        let s = &r.stats;
        totals.points_seen += s.points_seen;
        totals.points_used += s.points_used;
        totals.lattice_evaluations += s.lattice_evaluations;
        totals.margin_evaluations += s.margin_evaluations;
        totals.capped += s.capped;
        totals.refine_evaluations += s.refine_evaluations;
        totals.cells += s.cells;
        totals.secs += s.secs;
    }
    tracing::debug!(peak_rss_mb = super::peak_rss_bytes() >> 20, "stitch: owner values merged");
    let mut st = StitchStats::default();
    // Seam sign agreement (DESIGN §3): where a tile's margin overlaps its neighbour's own points,
    // both evaluated the same lattice points; compare their inside/outside per tile pair. The
    // margin fill comes after the comparison so that it compares owners' values only.
    let mut seams: BTreeMap<(TileId, TileId), (u64, u64)> = BTreeMap::new();
    let mut fill: Vec<([i64; 3], f32)> = Vec::new();
    for &t in &ids {
        let r = load_result(t)?;
        for (p, v) in r.margin_values {
            match g.field.get(p) {
                Some(owner_v) => {
                    let e = seams.entry((r.id, plan.owner(p))).or_default();
                    e.0 += 1;
                    e.1 += u64::from((v < 0.0) != (owner_v < 0.0));
                }
                None => fill.push((p, v)),
            }
        }
    }
    for (&(a, b), &(n, bad)) in &seams {
        st.seam_samples += n;
        st.seam_disagreements += bad;
        let frac = bad as f64 / n as f64;
        st.worst_seam_disagreement = st.worst_seam_disagreement.max(frac);
        if frac > 0.01 && n >= 20 {
            st.seams_failed += 1;
            tracing::warn!(tile = ?a, neighbour = ?b, samples = n, disagreeing = bad, "tiles disagree on inside/outside at a seam (> 1 %)");
        }
    }
    for (p, v) in fill {
        if g.field.get(p).is_none() {
            g.field.set(p, v);
            st.margin_filled += 1;
        }
    }
    let mut owners = Owners { plan, spill, field, cache: Vec::new(), capacity: cfg.cached_tiles, loads: 0, state_of };
    let mut gs = GrowStats::default();
    {
        let mut waves = 0u64;
        let mut repair = 0u64;
        let mut capped = 0u64;
        let mut failed_points = 0u64;
        let owners = &mut owners;
        let mut eval = |pts: &[[i64; 3]], out: &mut Vec<f32>| -> Result<(), MeshError> {
            out.clear();
            out.resize(pts.len(), OUTSIDE);
            if pts.is_empty() {
                return Ok(());
            }
            if waves >= cfg.max_repair_waves {
                capped += pts.len() as u64;
                return Ok(());
            }
            waves += 1;
            repair += pts.len() as u64;
            let mut by_owner: BTreeMap<TileId, Vec<usize>> = BTreeMap::new();
            for (i, &p) in pts.iter().enumerate() {
                let t = plan.owner(p);
                if cfg.failed.contains(&t) {
                    failed_points += 1;
                } else {
                    by_owner.entry(t).or_default().push(i);
                }
            }
            tracing::info!(
                wave = waves,
                points = pts.len(),
                owners = by_owner.len(),
                "stitch repair wave (owners evaluate points their growth did not reach)"
            );
            let mut vals = Vec::new();
            for (t, idx) in by_owner {
                let world: Vec<[f64; 3]> = idx.iter().map(|&i| lattice.world(pts[i])).collect();
                let lt = owners.get(t).map_err(|e| MeshError::Occupancy(format!("loading owner tile {t:?}: {e}")))?;
                lt.occ.eval_batch(&world, &mut vals)?;
                for (k, &i) in idx.iter().enumerate() {
                    out[i] = vals[k];
                }
            }
            Ok(())
        };
        let rules = GrowRules { may_eval: &|_| true, may_grow: &|_| true };
        // One batch per wave, so a wave is one round of owner loads.
        let wave_cfg = GrowConfig { batch_queries: usize::MAX, ..cfg.grow.clone() };
        let wave = g.cells.sorted();
        grow_core(&mut g, wave, &mut eval, &rules, &wave_cfg, &mut gs)?;
        st.repair_waves = waves;
        st.repair_evaluations = repair;
        st.capped_after_repair = capped;
        st.failed_tile_points = failed_points;
    }
    tracing::debug!(peak_rss_mb = super::peak_rss_bytes() >> 20, "stitch: margins and repairs done");
    let polys = polygonise(&g, false)?;
    tracing::debug!(peak_rss_mb = super::peak_rss_bytes() >> 20, vertices = polys.len(), "stitch: polygonised");
    let mut ts = vec![0.5; polys.len()];
    let mut todo: BTreeMap<TileId, Vec<usize>> = BTreeMap::new();
    for (i, k) in polys.keys.iter().enumerate() {
        match edge_t.get(k) {
            Some(t) if t.is_nan() => {
                st.linear_vertices += 1;
                ts[i] = linear(&polys.vertex(&g, i));
            }
            Some(&t) => ts[i] = t,
            None if cfg.failed.contains(&plan.owner(k.0)) => {
                st.linear_vertices += 1;
                ts[i] = linear(&polys.vertex(&g, i));
            }
            None => todo.entry(plan.owner(k.0)).or_default().push(i),
        }
    }
    drop(edge_t);
    for (t, idx) in todo {
        let verts: Vec<EdgeVertex> = idx.iter().map(|&i| polys.vertex(&g, i)).collect();
        let lt = owners.get(t)?;
        let r = refine(&verts, cfg.grow.refine_iterations, &mut lt.occ, cfg.grow.batch_queries, &mut gs)?;
        st.refined_at_stitch += idx.len() as u64;
        for (k, &i) in idx.iter().enumerate() {
            ts[i] = r[k];
        }
    }
    st.tile_loads = owners.loads;
    drop(owners);
    st.lattice_points = g.field.len() as u64;
    st.cells = g.cells.len() as u64;
    tracing::debug!(peak_rss_mb = super::peak_rss_bytes() >> 20, "stitch: edges refined");
    let mesh = assemble(&g, polys, &ts, None, &cfg.grow, &mut gs)?;
    tracing::debug!(peak_rss_mb = super::peak_rss_bytes() >> 20, "stitch: assembled");
    st.removed_components = gs.removed_components;
    st.secs = t0.elapsed().as_secs_f64();
    Ok((mesh, st, totals))
}

/// Linear interpolation of the zero crossing, kept strictly inside the edge.
fn linear(v: &EdgeVertex) -> f64 {
    let (a, b) = (v.fa as f64, v.fb as f64);
    let t = if a == b { 0.5 } else { a / (a - b) };
    if t.is_finite() { t.clamp(EDGE_EPS, 1.0 - EDGE_EPS) } else { 0.5 }
}
