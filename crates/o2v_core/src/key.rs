//! Integer voxel keys, the world <-> grid conversions, and a fast hasher for them.

use glam::{IVec3, Vec3};
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Largest absolute grid coordinate accepted; points farther out are rejected as invalid
/// (keeps every child and corner coordinate inside `i32`).
///
/// ```
/// use o2v_core::key::{MAX_GRID_COORD, voxel_key};
/// assert!(voxel_key(glam::Vec3::new(0.5 * MAX_GRID_COORD, 0.0, 0.0), 1.0).is_some());
/// assert!(voxel_key(glam::Vec3::new(MAX_GRID_COORD, 0.0, 0.0), 1.0).is_none());
/// ```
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
    let ((ox, x), (oy, y), (oz, z)) = (grid_floor(q.x), grid_floor(q.y), grid_floor(q.z));
    (ox & oy & oz).then_some(IVec3::new(x, y, z))
}

/// `(in_grid_range(q), floor(q))` for a grid coordinate `q` (a position in voxel units); the floor is 0 when `q` is
/// out of range (or NaN). Branch-free with a plain truncating conversion, so loops over many coordinates vectorise
/// (the saturating `as i32` does not: it is checked lane by lane).
///
/// ```
/// use o2v_core::key::{MAX_GRID_COORD, grid_floor};
/// assert_eq!((grid_floor(-0.5), grid_floor(2.0), grid_floor(-3.0)), ((true, -1), (true, 2), (true, -3)));
/// assert_eq!((grid_floor(f32::NAN), grid_floor(MAX_GRID_COORD)), ((false, 0), (false, 0)));
/// ```
#[inline(always)]
pub fn grid_floor(q: f32) -> (bool, i32) {
    let ok = in_grid_range(q);
    let q = if ok { q } else { 0.0 };
    // SAFETY: `q` is 0 or in the grid range (-MAX_GRID_COORD, MAX_GRID_COORD), so it is finite and its truncation
    // lies within i32 (|q| < 1e7 < 2^31), as `to_int_unchecked` requires.
    let i: i32 = unsafe { q.to_int_unchecked() };
    (ok, i - ((i as f32) > q) as i32)
}

/// Whether the grid coordinate `q` (a position in voxel units) lies in the grid range, `|floor(q)| <`
/// [`MAX_GRID_COORD`]; false for NaN and infinities. Branch-free, so loops over many coordinates vectorise.
///
/// ```
/// use o2v_core::key::{MAX_GRID_COORD, in_grid_range};
/// assert!(in_grid_range(-0.5) && in_grid_range(MAX_GRID_COORD - 1.0));
/// assert!(!in_grid_range(MAX_GRID_COORD) && !in_grid_range(f32::NAN) && !in_grid_range(f32::NEG_INFINITY));
/// ```
#[inline(always)]
pub fn in_grid_range(q: f32) -> bool {
    // |floor(q)| < MAX_GRID_COORD  <=>  -(MAX_GRID_COORD - 1) <= q < MAX_GRID_COORD (false for NaN)
    (1.0 - MAX_GRID_COORD..MAX_GRID_COORD).contains(&q)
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
///
/// ```
/// use std::hash::{BuildHasher, BuildHasherDefault};
/// let build = BuildHasherDefault::<o2v_core::key::KeyHasher>::default();
/// let key = glam::IVec3::new(1, 2, 3);
/// assert_eq!(build.hash_one(key), build.hash_one(key));
/// assert_ne!(build.hash_one(key), build.hash_one(glam::IVec3::new(3, 2, 1)));
/// ```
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
///
/// ```
/// let mut ids = o2v_core::key::KeyMap::default();
/// ids.insert(glam::IVec3::new(-1, 0, 4), 7u32);
/// assert_eq!(ids.get(&glam::IVec3::new(-1, 0, 4)), Some(&7));
/// ```
pub type KeyMap<V> = HashMap<IVec3, V, BuildHasherDefault<KeyHasher>>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_floor_is_floor_in_range_and_zero_outside() {
        let mut values = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999_8,
            -2.999_999_8,
            f32::MIN_POSITIVE,
        ];
        values.extend([
            -f32::MIN_POSITIVE,
            1.0 - MAX_GRID_COORD,
            MAX_GRID_COORD - 1.0,
            4_194_303.5,
            -8_388_607.0,
        ]);
        let mut x = 1.0e-3f32;
        while x < MAX_GRID_COORD {
            values.extend([x, -x, x + 0.5, -x - 0.5]);
            x *= 1.37;
        }
        for q in values {
            let in_range = q.floor().abs() < MAX_GRID_COORD;
            assert_eq!(
                grid_floor(q),
                (in_range, if in_range { q.floor() as i32 } else { 0 }),
                "q = {q}"
            );
            assert_eq!(in_grid_range(q), in_range, "q = {q}");
        }
        for q in [
            MAX_GRID_COORD,
            -MAX_GRID_COORD,
            1.0e9,
            -1.0e30,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ] {
            assert_eq!(grid_floor(q), (false, 0), "q = {q}");
        }
    }
}
