//! Closing thin tunnels (`mesh.tunnel_logit`, `recon`): holes through a surface across which the
//! field stays nearly inside are filled with a one-point-thick membrane, without adding any
//! component or handle, and without moving the surface anywhere else.
//!
//! Why: a learned field inside a thin wall is only weakly inside (both faces are close), and
//! where the wall thins further it tips over to weakly outside: a hole through the wall, one
//! handle more. Meshing a higher level set closes such holes (the thin-wall checkpoint's rotor
//! is genus 1 at the level 0.5 against 6 at 0) but moves the whole surface out (its Chamfer
//! distance +13 %; BENCHMARKS.md, Meshing, session 43) and would bridge close sheets. Here only
//! topology comes from the higher level: the lattice points just outside (`0 ≤ f < τ`,
//! "candidates") are added to the inside in increasing `f`, each only when it touches exactly
//! one local inside component (so no component is created or merged and no handle closed: it
//! can only fill a cavity or cut a tunnel), then every candidate that is a simple point (its
//! removal changes no topology) is taken out again in decreasing `f`. What stays are the points
//! that close a tunnel. Their values become `f − τ` (negative), so the membrane sits where the
//! level set `τ` would close the hole. A tunnel closed at both mouths encloses a void, which
//! [`remove_membrane_cavities`] drops from the mesh.
//!
//! Digital topology is that of the marching cubes of [`super::tables`]: inside corners are
//! separated on ambiguous faces, so the inside is 6-connected and the outside 18-connected; the
//! local tests are Bertrand's topological numbers for the (6+, 18) pair, over geodesic
//! neighbourhoods (`tests/topology.rs` checks them against the meshes' own components and
//! genus).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rustc_hash::FxHashMap;

use super::TriMesh;
use super::grow::{GrownField, add};
use super::tables::corner_offset;

/// Offsets of the 26 neighbours, in the order of their bit in a neighbourhood mask.
const OFFSETS: [[i64; 3]; 26] = {
    let mut t = [[0i64; 3]; 26];
    let mut n = 0;
    let mut i = 0;
    while i < 27 {
        if i != 13 {
            t[n] = [(i % 3) as i64 - 1, ((i / 3) % 3) as i64 - 1, (i / 9) as i64 - 1];
            n += 1;
        }
        i += 1;
    }
    t
};

fn sq(o: [i64; 3]) -> i64 {
    o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
}

/// Per neighbour, the neighbours `d`-adjacent to it within the neighbourhood (d = squared
/// distance: 1 for 6-adjacency, 2 for 18).
fn adjacency(d: i64) -> [u32; 26] {
    let mut t = [0u32; 26];
    for (i, a) in OFFSETS.iter().enumerate() {
        for (j, b) in OFFSETS.iter().enumerate() {
            let o = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
            if i != j && sq(o) <= d {
                t[i] |= 1 << j;
            }
        }
    }
    t
}

/// The local test's tables.
struct Tables {
    adj6: [u32; 26],
    adj18: [u32; 26],
    /// Neighbours 6-adjacent to the centre (faces).
    n6: u32,
    /// Neighbours 18-adjacent to the centre (faces and edges).
    n18: u32,
}

impl Tables {
    fn new() -> Tables {
        let mask = |d: i64| (0..26).filter(|&i| sq(OFFSETS[i]) <= d).fold(0u32, |m, i| m | 1 << i);
        Tables { adj6: adjacency(1), adj18: adjacency(2), n6: mask(1), n18: mask(2) }
    }

    /// Bertrand's geodesic neighbourhood of order `k`: the points of `set` reachable from
    /// `start ∩ set` in at most `k − 1` steps of `adj` within the 26-neighbourhood.
    fn geodesic(set: u32, adj: &[u32; 26], start: u32, k: u32) -> u32 {
        let mut g = set & start;
        for _ in 1..k {
            let mut next = g;
            let mut left = g;
            while left != 0 {
                let i = left.trailing_zeros() as usize;
                left &= left - 1;
                next |= adj[i] & set;
            }
            g = next;
        }
        g
    }

    /// Components of `set` (a neighbourhood mask) under `adj`.
    fn components(set: u32, adj: &[u32; 26]) -> u32 {
        let (mut left, mut n) = (set, 0);
        while left != 0 {
            let mut comp = 1u32 << left.trailing_zeros();
            let mut front = comp;
            while front != 0 {
                let i = front.trailing_zeros() as usize;
                front &= front - 1;
                let new = adj[i] & set & !comp;
                comp |= new;
                front |= new;
            }
            left &= !comp;
            n += 1;
        }
        n
    }

    /// T6+: the 6-components of the inside's geodesic neighbourhood of order 3 (from the
    /// centre's faces). Order 3 and not the whole 26-neighbourhood: a 6-path that needs four
    /// steps round the centre does not make two face neighbours one component here (a loop
    /// through it is a handle where the outside crosses a face diagonal).
    fn t_inside(&self, inside: u32) -> u32 {
        Self::components(Self::geodesic(inside, &self.adj6, self.n6, 3), &self.adj6)
    }

    /// T̄18: the 18-components of the outside's geodesic neighbourhood of order 2 (from the
    /// centre's faces and edges).
    fn t_outside(&self, inside: u32) -> u32 {
        let outside = !inside & ((1 << 26) - 1);
        Self::components(Self::geodesic(outside, &self.adj18, self.n18, 2), &self.adj18)
    }

    /// Whether flipping the centre changes no topology of the inside or the outside.
    fn simple(&self, inside: u32) -> bool {
        self.t_inside(inside) == 1 && self.t_outside(inside) == 1
    }
}

/// Whether the centre of a 26-neighbourhood (bit `i` set = [`neighbour_offsets`]`[i]` inside)
/// is a simple point of the (6, 18) topology of the meshes: adding or removing it changes no
/// component, cavity or handle of either side.
pub fn is_simple(inside: u32) -> bool {
    topological_numbers(inside) == (1, 1)
}

/// The topological numbers (T6 of the inside, T̄18 of the outside) of a 26-neighbourhood's
/// centre, bits as in [`is_simple`]: 1 and 1 for a simple point; T6 = 0 for an isolated point,
/// T̄18 = 0 for one the inside surrounds.
pub fn topological_numbers(inside: u32) -> (u32, u32) {
    let t = Tables::new();
    (t.t_inside(inside), t.t_outside(inside))
}

/// The 26 neighbour offsets, in the order of the bits of [`is_simple`]'s mask.
pub fn neighbour_offsets() -> &'static [[i64; 3]; 26] {
    &OFFSETS
}

/// What [`close_tunnels`] did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct TunnelStats {
    /// Lattice points with `0 ≤ f < τ` and a fully known neighbourhood.
    pub candidates: u64,
    /// Candidates the filling phase added.
    pub added: u64,
    /// Candidates left inside: the membranes.
    pub kept: u64,
    /// Cavities that two membranes of one tunnel enclosed, removed from the mesh.
    pub cavities_removed: u64,
}

/// Neighbour codes for points that are not candidates: inside, outside.
const FIXED_IN: u32 = u32::MAX - 1;
const FIXED_OUT: u32 = u32::MAX;

/// Queue entry: a value and a candidate, ordered by the value, then the index (deterministic).
#[derive(PartialEq)]
struct Entry(f32, u32);

impl Eq for Entry {}

impl PartialOrd for Entry {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

impl Ord for Entry {
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0).then(self.1.cmp(&o.1))
    }
}

/// Closes the tunnels of `g`'s inside (`f < 0`) that its `τ` level set closes, as the module
/// says; the kept points' values become `f − τ` and the cells around them are added to `g`'s
/// complete cells (their corners are known: only candidates with a fully evaluated
/// 26-neighbourhood take part). A non-positive or NaN `τ` does nothing.
pub fn close_tunnels(g: &mut GrownField, tau: f32) -> TunnelStats {
    let mut stats = TunnelStats::default();
    if tau.is_nan() || tau <= 0.0 {
        return stats;
    }
    let t = Tables::new();
    // Candidates in lattice order (the field's iteration order is its hash map's).
    let mut pts: Vec<([i64; 3], f32)> = g
        .field
        .iter()
        .filter(|&(_, v)| (0.0..tau).contains(&v))
        .filter(|&(p, _)| OFFSETS.iter().all(|&o| g.value(add(p, o)).is_some()))
        .collect();
    pts.sort_unstable_by_key(|&(p, _)| p);
    stats.candidates = pts.len() as u64;
    let index: FxHashMap<[i64; 3], u32> = pts.iter().enumerate().map(|(i, &(p, _))| (p, i as u32)).collect();
    let mut inside = vec![false; pts.len()];
    // Neighbour k of candidate i: a candidate's index, or a fixed side (FIXED_IN, FIXED_OUT).
    let nbr: Vec<[u32; 26]> = pts
        .iter()
        .map(|&(p, _)| {
            std::array::from_fn(|k| {
                let q = add(p, OFFSETS[k]);
                index.get(&q).copied().unwrap_or(if g.value(q).is_some_and(|v| v < 0.0) { FIXED_IN } else { FIXED_OUT })
            })
        })
        .collect();
    drop(index);
    let candidate = |j: u32| (j < FIXED_IN).then_some(j as usize);
    let mask = |i: usize, inside: &[bool]| {
        nbr[i].iter().enumerate().fold(0u32, |m, (k, &j)| {
            let ins = match candidate(j) {
                Some(j) => inside[j],
                None => j == FIXED_IN,
            };
            m | (ins as u32) << k
        })
    };
    // Filling: increasing f; a point that cannot be added now is looked at again when a
    // neighbour is.
    let mut heap: BinaryHeap<std::cmp::Reverse<Entry>> =
        pts.iter().enumerate().map(|(i, &(_, v))| std::cmp::Reverse(Entry(v, i as u32))).collect();
    while let Some(std::cmp::Reverse(Entry(v, i))) = heap.pop() {
        let i = i as usize;
        if inside[i] || t.t_inside(mask(i, &inside)) != 1 {
            continue;
        }
        inside[i] = true;
        stats.added += 1;
        for j in nbr[i].iter().filter_map(|&j| candidate(j)) {
            if !inside[j] {
                heap.push(std::cmp::Reverse(Entry(pts[j].1.max(v), j as u32)));
            }
        }
    }
    // Thinning: decreasing f; a point that is not simple now is looked at again when a
    // neighbour leaves.
    let mut heap: BinaryHeap<Entry> = (0..pts.len()).filter(|&i| inside[i]).map(|i| Entry(pts[i].1, i as u32)).collect();
    while let Some(Entry(v, i)) = heap.pop() {
        let i = i as usize;
        if !inside[i] || !t.simple(mask(i, &inside)) {
            continue;
        }
        inside[i] = false;
        for j in nbr[i].iter().filter_map(|&j| candidate(j)) {
            if inside[j] {
                heap.push(Entry(pts[j].1.min(v), j as u32));
            }
        }
    }
    for (i, &(p, v)) in pts.iter().enumerate() {
        if inside[i] {
            stats.kept += 1;
            g.membrane.push(p);
            g.field.set(p, v - tau);
            // The eight cells with `p` as a corner.
            for k in 0..8 {
                let o = corner_offset(k);
                g.cells.insert([p[0] - o[0], p[1] - o[1], p[2] - o[2]]);
            }
        }
    }
    stats
}

/// Removes the cavities membranes enclosed: a tunnel whose two mouths are both nearly inside
/// gets a membrane at each, and the stretch between them is a closed void, a component of its
/// own (negative volume). A whole closed component goes, so the mesh stays closed; a component
/// counts when its volume is negative and a vertex of it lies in a cell with a membrane point.
pub fn remove_membrane_cavities(mesh: TriMesh, g: &GrownField, stats: &mut TunnelStats) -> TriMesh {
    if g.membrane.is_empty() || mesh.triangles.is_empty() {
        return mesh;
    }
    let comps = mesh.triangle_components();
    let n = comps.iter().map(|&c| c as usize + 1).max().unwrap_or(0);
    let volume = mesh.component_volumes(&comps, n);
    let mut touches = vec![false; n];
    for (t, &c) in mesh.triangles.iter().zip(&comps) {
        if !touches[c as usize] {
            let cell = g.lattice.cell_of(mesh.positions[t[0] as usize]);
            // The membrane is sorted (lattice order).
            touches[c as usize] = (0..8).any(|k| g.membrane.binary_search(&add(cell, corner_offset(k))).is_ok());
        }
    }
    let gone: Vec<bool> = (0..n).map(|c| touches[c] && volume[c] < 0.0).collect();
    stats.cavities_removed += gone.iter().filter(|&&x| x).count() as u64;
    mesh.retain_triangles(|i| !gone[comps[i] as usize])
}
