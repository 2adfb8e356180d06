//! Integer voxel keys, the world <-> grid conversions, and a fast hasher for them.

use glam::{IVec3, Vec3};
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Largest absolute grid coordinate accepted; points farther out are rejected as invalid
/// (keeps every child and corner coordinate inside `i32`).
pub const MAX_GRID_COORD: f32 = 1.0e7;

/// The base-grid key of the voxel that holds `point`: `floor(point / voxel_size)` per axis.
/// Returns `None` for non-finite points or points beyond [`MAX_GRID_COORD`] voxels from the origin.
///
/// ```
/// use glam::{IVec3, Vec3};
/// assert_eq!(o2v_core::key::voxel_key(Vec3::new(0.17, -0.01, 0.0), 0.16), Some(IVec3::new(1, -1, 0)));
/// assert_eq!(o2v_core::key::voxel_key(Vec3::new(f32::NAN, 0.0, 0.0), 0.16), None);
/// ```
#[inline]
pub fn voxel_key(point: Vec3, voxel_size: f32) -> Option<IVec3> {
    let q = point / voxel_size;
    // |floor(q)| < MAX_GRID_COORD  <=>  -(MAX_GRID_COORD - 1) <= q < MAX_GRID_COORD (false for NaN and inf)
    let lo = 1.0 - MAX_GRID_COORD;
    let ok = |x: f32| (x >= lo) & (x < MAX_GRID_COORD);
    if ok(q.x) & ok(q.y) & ok(q.z) {
        Some(IVec3::new(floor_i32(q.x), floor_i32(q.y), floor_i32(q.z)))
    } else {
        None
    }
}

/// `x.floor() as i32` without a libm call, for `|x| < 2^31` (truncate, then correct negative non-integers);
/// exact, since every integer of that range that truncation returns is representable near `x`.
///
/// ```
/// use o2v_core::key::floor_i32;
/// assert_eq!((floor_i32(-0.5), floor_i32(-1.0), floor_i32(2.9), floor_i32(-0.0)), (-1, -1, 2, 0));
/// ```
#[inline(always)]
pub fn floor_i32(x: f32) -> i32 {
    let i = x as i32;
    i - ((i as f32) > x) as i32
}

/// The world position of the minimum corner of the voxel `key` in a grid of cell side `cell_size`.
///
/// ```
/// use glam::{IVec3, Vec3};
/// assert_eq!(o2v_core::key::key_origin(IVec3::new(1, 0, -1), 0.5), Vec3::new(0.5, 0.0, -0.5));
/// ```
#[inline]
pub fn key_origin(key: IVec3, cell_size: f32) -> Vec3 {
    key.as_vec3() * cell_size
}

/// Offset of corner / child `i` (0..8) of a cell: bit 0 -> x, bit 1 -> y, bit 2 -> z.
///
/// ```
/// use glam::IVec3;
/// assert_eq!(o2v_core::key::corner_offset(5), IVec3::new(1, 0, 1));
/// ```
#[inline]
pub const fn corner_offset(i: usize) -> IVec3 {
    IVec3::new((i & 1) as i32, ((i >> 1) & 1) as i32, ((i >> 2) & 1) as i32)
}

/// A small multiplicative hasher for integer keys (much faster than SipHash; keys are not adversarial).
#[derive(Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    #[inline]
    fn finish(&self) -> u64 {
        // final avalanche (splitmix64) so that hashbrown's top bits are well mixed
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    #[inline]
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    #[inline]
    fn write_i32(&mut self, i: i32) {
        self.write_u64(i as u32 as u64);
    }
    #[inline]
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(21) ^ i).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

/// Hash map from integer keys to ids using [`KeyHasher`].
pub type KeyMap<V> = HashMap<IVec3, V, BuildHasherDefault<KeyHasher>>;
