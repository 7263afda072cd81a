//! What the projector shows, as the rig sees it: an 8-bit grey raster of the
//! projector's size, supplied by the caller through [`ProjectorView`].
//!
//! The view is sampled when an exposure starts, so the same rig can look at
//! an offscreen render, an in-memory projector or a screenshot of a real X
//! screen.

/// An 8-bit grey raster, row-major, `data.len() == width * height`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GreyRaster {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl GreyRaster {
    pub fn filled(width: usize, height: usize, value: u8) -> Self {
        GreyRaster {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> u8) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        GreyRaster {
            width,
            height,
            data,
        }
    }

    pub fn is_consistent(&self) -> bool {
        self.width.checked_mul(self.height) == Some(self.data.len())
    }
}

/// Where the rig reads what the projector shows right now.
pub trait ProjectorView: Send + Sync {
    fn projector_image(&self) -> Result<GreyRaster, String>;
}

impl<F> ProjectorView for F
where
    F: Fn() -> Result<GreyRaster, String> + Send + Sync,
{
    fn projector_image(&self) -> Result<GreyRaster, String> {
        self()
    }
}

/// A projector frozen on one image.
impl ProjectorView for GreyRaster {
    fn projector_image(&self) -> Result<GreyRaster, String> {
        Ok(self.clone())
    }
}

/// A 128-bit content hash (two independent multiply-xorshift lanes over
/// 8-byte words) used to key the radiance cache and the noise streams. Not
/// cryptographic; the cache compares the full raster on a hit anyway.
pub(crate) fn content_hash(width: usize, height: usize, data: &[u8]) -> u128 {
    const K1: u64 = 0x9E37_79B9_7F4A_7C15;
    const K2: u64 = 0xC2B2_AE3D_27D4_EB4F;
    let mut a: u64 = 0x243F_6A88_85A3_08D3 ^ (width as u64);
    let mut b: u64 = 0x1319_8A2E_0370_7344 ^ (height as u64).rotate_left(32);
    let mut chunks = data.chunks_exact(8);
    for c in &mut chunks {
        let w = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        a = (a ^ w).wrapping_mul(K1).rotate_left(29);
        b = (b ^ w.rotate_left(17)).wrapping_mul(K2).rotate_left(31);
    }
    let mut tail = [0u8; 8];
    let rem = chunks.remainder();
    tail[..rem.len()].copy_from_slice(rem);
    let w = u64::from_le_bytes(tail) ^ ((rem.len() as u64) << 56);
    a = splitmix((a ^ w).wrapping_mul(K1) ^ data.len() as u64);
    b = splitmix((b ^ w.rotate_left(17)).wrapping_mul(K2) ^ a);
    ((a as u128) << 64) | b as u128
}

/// SplitMix64 finaliser: mixes all input bits into all output bits.
pub(crate) fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_sees_single_byte_and_shape_changes() {
        let a = GreyRaster::filled(64, 48, 10);
        let mut b = a.clone();
        b.data[1234] = 11;
        let h = |r: &GreyRaster| content_hash(r.width, r.height, &r.data);
        assert_ne!(h(&a), h(&b));
        let c = GreyRaster::filled(48, 64, 10);
        assert_ne!(h(&a), h(&c));
        assert_eq!(h(&a), h(&a.clone()));
        // Tail bytes (length not a multiple of 8) count too.
        let mut d = GreyRaster::filled(3, 3, 0);
        let e = d.clone();
        d.data[8] = 1;
        assert_ne!(h(&d), h(&e));
    }

    #[test]
    fn closures_and_rasters_are_views() {
        let r = GreyRaster::filled(2, 2, 7);
        let v: &dyn ProjectorView = &r;
        assert_eq!(v.projector_image().unwrap(), r);
        let f = || Err::<GreyRaster, String>("screen gone".into());
        let v: &dyn ProjectorView = &f;
        assert_eq!(v.projector_image().unwrap_err(), "screen gone");
    }
}
