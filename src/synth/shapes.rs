//! Procedural solids with an exact inside test (signed-distance bound, f ≥ 0 outside):
//! CAD-like CSG, building-like volumes and organic blobs, deterministic by seed.

use crate::model::knn::Rng;

/// 3×3 rotation, row-major.
pub type Mat3 = [[f64; 3]; 3];

/// A random rotation (uniform via a random unit quaternion).
pub fn random_rotation(rng: &mut Rng) -> Mat3 {
    let (u1, u2, u3) = (rng.f64(), rng.f64(), rng.f64());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let t = std::f64::consts::TAU;
    let (x, y, z, w) = (a * (t * u2).sin(), a * (t * u2).cos(), b * (t * u3).sin(), b * (t * u3).cos());
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// `m · v`.
pub fn mul(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

/// `mᵀ · v`.
pub fn mul_t(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|c| m[0][c] * v[0] + m[1][c] * v[1] + m[2][c] * v[2])
}

/// A solid.
#[derive(Debug, Clone)]
pub enum Solid {
    /// Box with rounded edges (radius 0 = sharp).
    Box {
        /// Half extents.
        half: [f64; 3],
        /// Edge radius.
        round: f64,
    },
    /// Sphere.
    Sphere {
        /// Radius.
        r: f64,
    },
    /// Capped cylinder along z.
    Cylinder {
        /// Radius.
        r: f64,
        /// Half height.
        h: f64,
    },
    /// Torus around z.
    Torus {
        /// Major radius.
        major: f64,
        /// Minor radius.
        minor: f64,
    },
    /// Cone along z, apex up, base radius `r` at z = -h, apex at z = +h.
    Cone {
        /// Base radius.
        r: f64,
        /// Half height.
        h: f64,
    },
    /// Half-space `n·p ≤ d` (for roofs and chamfers; only inside intersections).
    HalfSpace {
        /// Unit normal.
        n: [f64; 3],
        /// Offset.
        d: f64,
    },
    /// Rigid transform of a solid: `inner(rotᵀ (p − t))`.
    Xf {
        /// Rotation.
        rot: Mat3,
        /// Translation.
        t: [f64; 3],
        /// The solid.
        inner: Box<Solid>,
    },
    /// Union.
    Union(Vec<Solid>),
    /// Intersection.
    Inter(Vec<Solid>),
    /// First minus the rest.
    Diff(Box<Solid>, Vec<Solid>),
    /// Smooth union with blend radius `k` (organic shapes).
    Smooth(Vec<Solid>, f64),
}

fn len3(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

impl Solid {
    /// Signed distance bound: negative inside, a lower bound of the distance outside.
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        match self {
            Solid::Box { half, round } => {
                let q: [f64; 3] = std::array::from_fn(|a| p[a].abs() - (half[a] - round));
                len3(q.map(|v| v.max(0.0))) + q[0].max(q[1]).max(q[2]).min(0.0) - round
            }
            Solid::Sphere { r } => len3(p) - r,
            Solid::Cylinder { r, h } => {
                let d = [(p[0] * p[0] + p[1] * p[1]).sqrt() - r, p[2].abs() - h];
                d[0].max(d[1]).min(0.0) + (d[0].max(0.0).powi(2) + d[1].max(0.0).powi(2)).sqrt()
            }
            Solid::Torus { major, minor } => {
                let q = (p[0] * p[0] + p[1] * p[1]).sqrt() - major;
                (q * q + p[2] * p[2]).sqrt() - minor
            }
            Solid::Cone { r, h } => {
                // Intersection of the slab |z| ≤ h and the infinite cone; a valid bound.
                let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
                let slope = r / (2.0 * h);
                let cone = (rho - slope * (h - p[2])) / (1.0 + slope * slope).sqrt();
                cone.max(p[2].abs() - h)
            }
            Solid::HalfSpace { n, d } => n[0] * p[0] + n[1] * p[1] + n[2] * p[2] - d,
            Solid::Xf { rot, t, inner } => inner.sdf(mul_t(rot, [p[0] - t[0], p[1] - t[1], p[2] - t[2]])),
            Solid::Union(v) => v.iter().map(|s| s.sdf(p)).fold(f64::INFINITY, f64::min),
            Solid::Inter(v) => v.iter().map(|s| s.sdf(p)).fold(f64::NEG_INFINITY, f64::max),
            Solid::Diff(a, v) => v.iter().fold(a.sdf(p), |d, s| d.max(-s.sdf(p))),
            Solid::Smooth(v, k) => {
                let mut d = f64::INFINITY;
                for s in v {
                    let b = s.sdf(p);
                    if d.is_infinite() {
                        d = b;
                    } else {
                        let hh = (0.5 + 0.5 * (b - d) / k).clamp(0.0, 1.0);
                        d = b * (1.0 - hh) + d * hh - k * hh * (1.0 - hh);
                    }
                }
                d
            }
        }
    }

    /// Outward normal by central differences.
    pub fn normal(&self, p: [f64; 3]) -> [f64; 3] {
        let e = 1e-5;
        let g: [f64; 3] = std::array::from_fn(|a| {
            let mut q1 = p;
            let mut q0 = p;
            q1[a] += e;
            q0[a] -= e;
            self.sdf(q1) - self.sdf(q0)
        });
        let l = len3(g).max(1e-300);
        g.map(|v| v / l)
    }
}

fn u(rng: &mut Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.f64()
}

fn place(rng: &mut Rng, s: Solid, spread: f64) -> Solid {
    Solid::Xf {
        rot: random_rotation(rng),
        t: [u(rng, -spread, spread), u(rng, -spread, spread), u(rng, -spread, spread)],
        inner: Box::new(s),
    }
}

fn primitive(rng: &mut Rng, scale: f64) -> Solid {
    match rng.below(5) {
        0 => {
            let half = [u(rng, 0.08, 0.3) * scale, u(rng, 0.08, 0.3) * scale, u(rng, 0.05, 0.3) * scale];
            let round = if rng.f64() < 0.5 { 0.0 } else { u(rng, 0.0, 0.3) * half[0].min(half[1]).min(half[2]) };
            Solid::Box { half, round }
        }
        1 => Solid::Sphere { r: u(rng, 0.08, 0.3) * scale },
        2 => Solid::Cylinder { r: u(rng, 0.04, 0.25) * scale, h: u(rng, 0.05, 0.3) * scale },
        3 => {
            let major = u(rng, 0.12, 0.3) * scale;
            Solid::Torus { major, minor: u(rng, 0.03, 0.5) * major }
        }
        _ => Solid::Cone { r: u(rng, 0.08, 0.25) * scale, h: u(rng, 0.08, 0.3) * scale },
    }
}

/// CAD-like: unions of primitives with drilled holes and cut-outs.
pub fn cad(rng: &mut Rng) -> Solid {
    let n = 1 + rng.below(4);
    let body: Vec<Solid> = (0..n)
        .map(|_| {
            let p = primitive(rng, 1.0);
            place(rng, p, 0.15)
        })
        .collect();
    let body = Solid::Union(body);
    let cuts = rng.below(4);
    if cuts == 0 {
        return body;
    }
    let holes: Vec<Solid> = (0..cuts)
        .map(|_| {
            if rng.f64() < 0.6 {
                let r = u(rng, 0.02, 0.08);
                place(rng, Solid::Cylinder { r, h: 1.0 }, 0.15)
            } else {
                let p = primitive(rng, 0.6);
                place(rng, p, 0.25)
            }
        })
        .collect();
    Solid::Diff(Box::new(body), holes)
}

/// Building-like: storeys with window and door openings, a pitched, hip or flat roof, columns.
pub fn building(rng: &mut Rng) -> Solid {
    let (w, d) = (u(rng, 0.2, 0.4), u(rng, 0.15, 0.35));
    let storeys = 1 + rng.below(3);
    let sh = u(rng, 0.08, 0.14);
    let hgt = storeys as f64 * sh;
    let z0 = -0.3;
    let walls = Solid::Box { half: [w, d, hgt / 2.0], round: 0.0 };
    let walls = Solid::Xf { rot: ident(), t: [0.0, 0.0, z0 + hgt / 2.0], inner: Box::new(walls) };
    let mut openings = Vec::new();
    for s in 0..storeys {
        let zc = z0 + (s as f64 + 0.55) * sh;
        let nwin = 2 + rng.below(3);
        for k in 0..nwin {
            let x = -w + (k as f64 + 0.5) * 2.0 * w / nwin as f64;
            let win = Solid::Box { half: [0.3 * w / nwin as f64, d + 0.05, 0.25 * sh], round: 0.0 };
            openings.push(Solid::Xf { rot: ident(), t: [x, 0.0, zc], inner: Box::new(win) });
        }
    }
    let door = Solid::Box { half: [0.06, 0.02, 0.4 * sh], round: 0.0 };
    openings.push(Solid::Xf { rot: ident(), t: [0.0, -d, z0 + 0.4 * sh], inner: Box::new(door) });
    let mut parts = vec![Solid::Diff(Box::new(walls), openings)];
    // Hollow interior keeps walls thin (rooms), as scans of buildings see them.
    let ztop = z0 + hgt;
    let roof_h = u(rng, 0.05, 0.2);
    match rng.below(3) {
        0 => {
            // Pitched: slab cut by two planes.
            let slope = roof_h / d;
            let n = 1.0 / (1.0 + slope * slope).sqrt();
            let slab = Solid::Xf {
                rot: ident(),
                t: [0.0, 0.0, ztop + roof_h / 2.0],
                inner: Box::new(Solid::Box { half: [w + 0.02, d + 0.02, roof_h / 2.0], round: 0.0 }),
            };
            parts.push(Solid::Inter(vec![
                slab,
                Solid::HalfSpace { n: [0.0, slope * n, n], d: (ztop + roof_h) * n },
                Solid::HalfSpace { n: [0.0, -slope * n, n], d: (ztop + roof_h) * n },
            ]));
        }
        1 => {
            let slab = Solid::Xf {
                rot: ident(),
                t: [0.0, 0.0, ztop + roof_h / 2.0],
                inner: Box::new(Solid::Box { half: [w + 0.02, d + 0.02, roof_h / 2.0], round: 0.0 }),
            };
            let mut planes = vec![slab];
            for (nx, ny, half) in [(1.0, 0.0, w), (-1.0, 0.0, w), (0.0, 1.0, d), (0.0, -1.0, d)] {
                let slope = roof_h / half;
                let n = 1.0 / (1.0 + slope * slope).sqrt();
                planes.push(Solid::HalfSpace { n: [nx * slope * n, ny * slope * n, n], d: (ztop + roof_h) * n });
            }
            parts.push(Solid::Inter(planes));
        }
        _ => {
            parts.push(Solid::Xf {
                rot: ident(),
                t: [0.0, 0.0, ztop + 0.015],
                inner: Box::new(Solid::Box { half: [w + 0.03, d + 0.03, 0.015], round: 0.0 }),
            });
            if rng.f64() < 0.5 {
                parts.push(Solid::Xf { rot: ident(), t: [0.0, 0.0, ztop], inner: Box::new(Solid::Sphere { r: 0.6 * w.min(d) }) });
            }
        }
    }
    if rng.f64() < 0.5 {
        for k in 0..4 {
            let x = -w + (k as f64 + 0.5) * 2.0 * w / 4.0;
            parts.push(Solid::Xf {
                rot: ident(),
                t: [x, -d - 0.06, z0 + sh / 2.0],
                inner: Box::new(Solid::Cylinder { r: 0.02, h: sh / 2.0 }),
            });
        }
    }
    if rng.f64() < 0.5 {
        // Stairs in front of the door.
        for k in 0..3 {
            let kk = k as f64;
            parts.push(Solid::Xf {
                rot: ident(),
                t: [0.0, -d - 0.03 - 0.03 * kk, z0 + 0.01 * (3.0 - kk)],
                inner: Box::new(Solid::Box { half: [0.1, 0.015, 0.01 * (3.0 - kk)], round: 0.0 }),
            });
        }
    }
    Solid::Xf { rot: random_rotation(rng), t: [0.0; 3], inner: Box::new(Solid::Union(parts)) }
}

/// Organic / heritage-like: smooth blends of blobs stacked like a statue.
pub fn organic(rng: &mut Rng) -> Solid {
    let n = 3 + rng.below(6);
    let mut blobs = Vec::new();
    let mut z = -0.3;
    for _ in 0..n {
        let r = u(rng, 0.06, 0.18);
        let s = if rng.f64() < 0.7 {
            Solid::Sphere { r }
        } else {
            Solid::Box { half: [r, r * u(rng, 0.5, 1.0), r * u(rng, 0.5, 1.0)], round: 0.5 * r }
        };
        blobs.push(Solid::Xf { rot: random_rotation(rng), t: [u(rng, -0.12, 0.12), u(rng, -0.12, 0.12), z], inner: Box::new(s) });
        z += u(rng, 0.05, 0.15);
    }
    Solid::Xf { rot: random_rotation(rng), t: [0.0; 3], inner: Box::new(Solid::Smooth(blobs, u(rng, 0.02, 0.08))) }
}

/// Tubes passing close to each other (knots, chains, wire frames): unions of thin tori and
/// bars placed within about one tube diameter of each other, so that the free space between
/// two tubes is as narrow as the tubes.
pub fn tubes(rng: &mut Rng) -> Solid {
    let n = 2 + rng.below(5);
    let minor = u(rng, 0.02, 0.06);
    let parts: Vec<Solid> = (0..n)
        .map(|_| {
            let m = minor * u(rng, 0.7, 1.3);
            let s = if rng.f64() < 0.75 {
                Solid::Torus { major: u(rng, 0.12, 0.3), minor: m }
            } else {
                Solid::Cylinder { r: m, h: u(rng, 0.15, 0.4) }
            };
            place(rng, s, 0.12)
        })
        .collect();
    Solid::Union(parts)
}

/// Thin-walled solids whose inside is open to the scanner (pipes, cups, bowls, a rim on
/// spokes, as rotors and housings): walls `wall` thick, object units (the default runs':
/// 0.015–0.06, `train.thin_wall_min/max`).
pub fn shells(rng: &mut Rng, wall: (f64, f64)) -> Solid {
    let t = u(rng, wall.0, wall.1);
    let r = u(rng, 0.15, 0.4);
    let h = u(rng, 0.05, 0.3);
    let shifted = |s: Solid, z: f64| Solid::Xf { rot: ident(), t: [0.0, 0.0, z], inner: Box::new(s) };
    let body = match rng.below(4) {
        // Pipe, open at both ends.
        0 => Solid::Diff(Box::new(Solid::Cylinder { r, h }), vec![Solid::Cylinder { r: r - t, h: h + 1.0 }]),
        // Cup: the bore stops a wall above the bottom.
        1 => Solid::Diff(Box::new(Solid::Cylinder { r, h }), vec![shifted(Solid::Cylinder { r: r - t, h }, t)]),
        // Bowl: a hollow sphere's lower part.
        2 => Solid::Inter(vec![
            Solid::Diff(Box::new(Solid::Sphere { r }), vec![Solid::Sphere { r: r - t }]),
            Solid::HalfSpace { n: [0.0, 0.0, 1.0], d: u(rng, -0.5, 0.5) * r },
        ]),
        // Rim on spokes around a hub.
        _ => {
            let rim = Solid::Diff(Box::new(Solid::Cylinder { r, h }), vec![Solid::Cylinder { r: r - t, h: h + 1.0 }]);
            let hub_r = u(rng, 0.03, 0.1);
            let mut parts = vec![rim, Solid::Cylinder { r: hub_r, h: h * u(rng, 0.8, 1.5) }];
            let spokes = 3 + rng.below(4);
            let a0 = u(rng, 0.0, std::f64::consts::TAU);
            for k in 0..spokes {
                let a = a0 + std::f64::consts::TAU * k as f64 / spokes as f64;
                let (c, sn) = (a.cos(), a.sin());
                let rot = [[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]];
                let half = [0.5 * (r - 0.5 * t), u(rng, 0.5, 1.5) * t, h * u(rng, 0.3, 1.0)];
                let bar = Solid::Box { half, round: 0.0 };
                parts.push(Solid::Xf { rot, t: [0.5 * (r - 0.5 * t) * c, 0.5 * (r - 0.5 * t) * sn, 0.0], inner: Box::new(bar) });
            }
            Solid::Union(parts)
        }
    };
    Solid::Xf { rot: random_rotation(rng), t: [0.0; 3], inner: Box::new(body) }
}

/// A thin shape: shells with probability `shell_share`, tubes otherwise (the families the
/// variation [`crate::synth::Variation::thin_fraction`] mixes in).
pub fn thin_shape(rng: &mut Rng, shell_share: f64, wall: (f64, f64)) -> Solid {
    // Tubes below the draw's threshold, as the first thin run (`tools/train_thin.toml`) drew them.
    if rng.f64() < 1.0 - shell_share { tubes(rng) } else { shells(rng, wall) }
}

/// The identity rotation.
pub fn ident() -> Mat3 {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

/// A shape of a random family: CAD 50 %, building 25 %, organic 25 %.
pub fn random_shape(rng: &mut Rng) -> Solid {
    match rng.below(4) {
        0 | 1 => cad(rng),
        2 => building(rng),
        _ => organic(rng),
    }
}
