//! Marching-cubes case tables, generated at start-up from one face rule instead of copied.
//!
//! Why generated: the classic 256-case tables resolve ambiguous faces differently in
//! complementary cases, which leaves holes between cells. Here every cube face is resolved from
//! its own four corner signs only ("inside corners are separated", i.e. on a face whose diagonal
//! corners are inside, each inside corner gets its own segment), so the two cells sharing a face
//! always cut it the same way and the mesh is closed by construction. Per case we store the
//! closed loops of edge crossings on the cube surface, oriented so that triangles fanned from
//! them face outward (towards f ≥ 0).
//!
//! Conventions: corner `c` has offsets `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`; bit `c` of the case
//! index is set when corner `c` is inside (f < 0). Edge `e = 4 * axis + k` joins corner
//! [`EDGE_CORNERS`]`[e].0` and the corner one step along `axis`.

use std::sync::OnceLock;

/// The two corners of each of the 12 cube edges; the first is the lower one along the axis.
pub const EDGE_CORNERS: [(u8, u8); 12] = {
    let mut t = [(0u8, 0u8); 12];
    let mut axis = 0;
    while axis < 3 {
        let mut k = 0;
        let mut n = 0;
        let mut c = 0u8;
        while c < 8 {
            if c & (1 << axis) == 0 {
                t[axis * 4 + n] = (c, c | (1 << axis));
                n += 1;
            }
            c += 1;
            k += 1;
        }
        let _ = k;
        axis += 1;
    }
    t
};

/// Axis of an edge.
pub const fn edge_axis(e: usize) -> usize {
    e / 4
}

/// Corner offset.
pub const fn corner_offset(c: u8) -> [i64; 3] {
    [(c & 1) as i64, ((c >> 1) & 1) as i64, ((c >> 2) & 1) as i64]
}

/// Loops of one case: edge ids, each loop in outward order.
#[derive(Debug, Clone, Default)]
pub struct CaseLoops {
    /// The loops.
    pub loops: Vec<Vec<u8>>,
}

fn edge_of(a: u8, b: u8) -> usize {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    EDGE_CORNERS.iter().position(|&(x, y)| x == lo && y == hi).expect("corners are adjacent")
}

fn pos(c: u8) -> [f64; 3] {
    let o = corner_offset(c);
    [o[0] as f64, o[1] as f64, o[2] as f64]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn mid(e: usize) -> [f64; 3] {
    let (a, b) = EDGE_CORNERS[e];
    let (pa, pb) = (pos(a), pos(b));
    [(pa[0] + pb[0]) / 2.0, (pa[1] + pb[1]) / 2.0, (pa[2] + pb[2]) / 2.0]
}

fn build_case(case: u8) -> CaseLoops {
    let inside = |c: u8| case & (1 << c) != 0;
    // next[e] = the edge following e in its loop.
    let mut next = [usize::MAX; 12];
    for axis in 0..3 {
        for side in 0..2u8 {
            // The face's corners in cyclic order.
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let base = side << axis;
            let cyc = [base, base | (1 << u), base | (1 << u) | (1 << v), base | (1 << v)];
            let mut m = [0.0; 3];
            m[axis] = if side == 1 { 1.0 } else { -1.0 };
            let centre = {
                let mut c = [0.5; 3];
                c[axis] = side as f64;
                c
            };
            let crossings: Vec<usize> = (0..4).filter(|&i| inside(cyc[i]) != inside(cyc[(i + 1) % 4])).collect();
            // Segments as (edge a, edge b, in-face direction from inside to outside).
            let mut segs: Vec<(usize, usize, [f64; 3])> = Vec::new();
            match crossings.len() {
                0 => {}
                2 => {
                    let ea = edge_of(cyc[crossings[0]], cyc[(crossings[0] + 1) % 4]);
                    let eb = edge_of(cyc[crossings[1]], cyc[(crossings[1] + 1) % 4]);
                    let (mut ci, mut co, mut ni, mut no) = ([0.0; 3], [0.0; 3], 0.0, 0.0);
                    for &c in &cyc {
                        let p = pos(c);
                        if inside(c) {
                            ci = [ci[0] + p[0], ci[1] + p[1], ci[2] + p[2]];
                            ni += 1.0;
                        } else {
                            co = [co[0] + p[0], co[1] + p[1], co[2] + p[2]];
                            no += 1.0;
                        }
                    }
                    let n = sub([co[0] / no, co[1] / no, co[2] / no], [ci[0] / ni, ci[1] / ni, ci[2] / ni]);
                    segs.push((ea, eb, n));
                }
                4 => {
                    // Ambiguous face: cut off each inside corner on its own.
                    for i in 0..4 {
                        if inside(cyc[i]) {
                            let prev = cyc[(i + 3) % 4];
                            let nxt = cyc[(i + 1) % 4];
                            let ea = edge_of(prev, cyc[i]);
                            let eb = edge_of(cyc[i], nxt);
                            segs.push((ea, eb, sub(centre, pos(cyc[i]))));
                        }
                    }
                }
                _ => unreachable!("a square has an even number of sign changes"),
            }
            for (ea, eb, n) in segs {
                // Boundary direction of the outward-oriented patch: d = n × m.
                let d = cross(n, m);
                let (from, to) = if dot(sub(mid(eb), mid(ea)), d) > 0.0 { (ea, eb) } else { (eb, ea) };
                debug_assert_eq!(next[from], usize::MAX);
                next[from] = to;
            }
        }
    }
    let mut seen = [false; 12];
    let mut loops = Vec::new();
    for start in 0..12 {
        if next[start] == usize::MAX || seen[start] {
            continue;
        }
        let mut lp = Vec::new();
        let mut e = start;
        while !seen[e] {
            seen[e] = true;
            lp.push(e as u8);
            e = next[e];
        }
        loops.push(lp);
    }
    CaseLoops { loops }
}

/// The 256 cases.
pub fn cases() -> &'static [CaseLoops; 256] {
    static T: OnceLock<Box<[CaseLoops; 256]>> = OnceLock::new();
    T.get_or_init(|| {
        let v: Vec<CaseLoops> = (0..=255u8).map(build_case).collect();
        v.try_into().expect("256 cases")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_crossing_edge_is_in_exactly_one_loop() {
        for case in 0..=255u8 {
            let inside = |c: u8| case & (1 << c) != 0;
            let mut count = [0; 12];
            for lp in &cases()[case as usize].loops {
                assert!(lp.len() >= 3, "case {case}: loop {lp:?}");
                for &e in lp {
                    count[e as usize] += 1;
                }
            }
            for (e, &(a, b)) in EDGE_CORNERS.iter().enumerate() {
                let want = usize::from(inside(a) != inside(b));
                assert_eq!(count[e], want, "case {case} edge {e}");
            }
        }
    }

    #[test]
    fn single_inside_corner_gives_one_outward_triangle() {
        // Corner 0 inside: the triangle's normal must point away from corner 0.
        let lp = &cases()[1].loops;
        assert_eq!(lp.len(), 1);
        let p: Vec<[f64; 3]> = lp[0].iter().map(|&e| mid(e as usize)).collect();
        let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
        assert!(dot(n, [1.0, 1.0, 1.0]) > 0.0, "normal {n:?} points into the inside corner");
    }
}
