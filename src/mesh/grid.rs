//! Sparse storage over the i64 lattice in 8³ blocks: field values (NaN = not evaluated) and
//! cell flags. Memory grows with the surface, not the volume.

use rustc_hash::FxHashMap;

const B: i64 = 8;
const BN: usize = 512;

#[inline]
fn split(p: [i64; 3]) -> ([i64; 3], usize) {
    let b = [p[0].div_euclid(B), p[1].div_euclid(B), p[2].div_euclid(B)];
    let l = [p[0].rem_euclid(B), p[1].rem_euclid(B), p[2].rem_euclid(B)];
    (b, (l[0] + B * (l[1] + B * l[2])) as usize)
}

/// The point of block `b`'s entry `i`: the inverse of [`split`].
#[inline]
fn join(b: [i64; 3], i: usize) -> [i64; 3] {
    let i = i as i64;
    [b[0] * B + i % B, b[1] * B + (i / B) % B, b[2] * B + i / (B * B)]
}

/// Field values per lattice point.
#[derive(Default)]
pub struct SparseField {
    blocks: FxHashMap<[i64; 3], Box<[f32; BN]>>,
    len: usize,
}

impl SparseField {
    /// The value, if evaluated.
    #[inline]
    pub fn get(&self, p: [i64; 3]) -> Option<f32> {
        let (b, i) = split(p);
        let v = self.blocks.get(&b)?[i];
        (!v.is_nan()).then_some(v)
    }

    /// Stores a value. NaN values are stored as +1 (outside): a model that returns NaN must not
    /// make a lattice point look unevaluated.
    #[inline]
    pub fn set(&mut self, p: [i64; 3], v: f32) {
        let (b, i) = split(p);
        let blk = self.blocks.entry(b).or_insert_with(|| Box::new([f32::NAN; BN]));
        if blk[i].is_nan() {
            self.len += 1;
        }
        blk[i] = if v.is_nan() { 1.0 } else { v };
    }

    /// Number of evaluated points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Bytes held (blocks and their map entries).
    pub fn bytes(&self) -> u64 {
        self.blocks.len() as u64 * (BN as u64 * 4 + 48)
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Every evaluated point and its value, each once, in no particular order.
    pub fn iter(&self) -> impl Iterator<Item = ([i64; 3], f32)> + '_ {
        self.blocks.iter().flat_map(|(b, blk)| blk.iter().enumerate().filter(|(_, v)| !v.is_nan()).map(move |(i, &v)| (join(*b, i), v)))
    }
}

/// A set of lattice cells.
#[derive(Default)]
pub struct CellSet {
    blocks: FxHashMap<[i64; 3], Box<[u64; BN / 64]>>,
    len: usize,
}

impl CellSet {
    /// Inserts; returns true if it was absent.
    #[inline]
    pub fn insert(&mut self, c: [i64; 3]) -> bool {
        let (b, i) = split(c);
        let blk = self.blocks.entry(b).or_insert_with(|| Box::new([0; BN / 64]));
        let (w, bit) = (i / 64, 1u64 << (i % 64));
        if blk[w] & bit != 0 {
            return false;
        }
        blk[w] |= bit;
        self.len += 1;
        true
    }

    /// Membership.
    #[inline]
    pub fn contains(&self, c: [i64; 3]) -> bool {
        let (b, i) = split(c);
        self.blocks.get(&b).is_some_and(|blk| blk[i / 64] & (1u64 << (i % 64)) != 0)
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Bytes held (blocks and their map entries).
    pub fn bytes(&self) -> u64 {
        self.blocks.len() as u64 * (BN as u64 / 8 + 48)
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The cells in the inclusive box `lo ..= hi`, sorted.
    pub fn in_box(&self, lo: [i64; 3], hi: [i64; 3]) -> Vec<[i64; 3]> {
        let (bl, bh) = (lo.map(|v| v.div_euclid(B)), hi.map(|v| v.div_euclid(B)));
        let mut out = Vec::new();
        // Visit the box's blocks when they are fewer than the set's (a small window of a large
        // set), else the set's blocks.
        let in_box_blocks = (0..3).map(|a| (bh[a] - bl[a] + 1) as u128).product::<u128>();
        let blocks: Vec<(&[i64; 3], &Box<[u64; BN / 64]>)> = if in_box_blocks < self.blocks.len() as u128 {
            let mut v = Vec::new();
            for x in bl[0]..=bh[0] {
                for y in bl[1]..=bh[1] {
                    for z in bl[2]..=bh[2] {
                        if let Some(e) = self.blocks.get_key_value(&[x, y, z]) {
                            v.push(e);
                        }
                    }
                }
            }
            v
        } else {
            self.blocks.iter().filter(|(b, _)| (0..3).all(|a| b[a] >= bl[a] && b[a] <= bh[a])).collect()
        };
        for (b, blk) in blocks {
            for i in 0..BN {
                if blk[i / 64] & (1u64 << (i % 64)) != 0 {
                    let c = [b[0] * B + i as i64 % B, b[1] * B + (i as i64 / B) % B, b[2] * B + i as i64 / (B * B)];
                    if (0..3).all(|a| c[a] >= lo[a] && c[a] <= hi[a]) {
                        out.push(c);
                    }
                }
            }
        }
        out.sort_unstable();
        out
    }

    /// All cells in a deterministic (sorted) order.
    pub fn sorted(&self) -> Vec<[i64; 3]> {
        let mut keys: Vec<&[i64; 3]> = self.blocks.keys().collect();
        keys.sort_unstable();
        let mut out = Vec::with_capacity(self.len);
        for b in keys {
            let blk = &self.blocks[b];
            for i in 0..BN {
                if blk[i / 64] & (1u64 << (i % 64)) != 0 {
                    let l = [i as i64 % B, (i as i64 / B) % B, i as i64 / (B * B)];
                    out.push([b[0] * B + l[0], b[1] * B + l[1], b[2] * B + l[2]]);
                }
            }
        }
        out.sort_unstable();
        out
    }
}
