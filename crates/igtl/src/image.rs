//! The IMAGE body (OpenIGTLink image header version 1) for a scalar `int16` volume, and
//! the `GET_IMAGE` query.
//!
//! The 72-byte image header, then the voxels:
//!
//! | field | type | |
//! |---|---|---|
//! | version | u16 | 1 |
//! | components | u8 | 1 (scalar) |
//! | scalar type | u8 | 4 (`int16`) |
//! | endian | u8 | 1 big, 2 little (of the voxels; the header is big-endian) |
//! | coordinate | u8 | 1 RAS, 2 LPS |
//! | size | u16\[3\] | voxels along i, j, k |
//! | t, s, n | f32\[3\] each | the i, j and k axes times their spacing (mm) |
//! | p | f32\[3\] | the world position of the image's *centre* (mm) |
//! | subvolume offset, size | u16\[3\] each | 0 and `size`: the whole volume |
//!
//! [`Image`] keeps the fields as the wire has them (so decoding and re-encoding is
//! exact); [`Image::from_ijk_to_world`] and [`Image::ijk_to_world`] convert from and to
//! the usual matrix with the position of voxel (0, 0, 0), `p = origin + M (size - 1) / 2`.
//! The voxels are `i` fastest, then `j`, then `k`. Subvolumes and other scalar types are
//! not read.

use std::sync::Arc;

/// Size of the image header (bytes).
pub const IMAGE_HEADER_SIZE: usize = 72;

/// An IMAGE body: a scalar `int16` volume and its geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Voxels along i, j, k.
    pub size: [u16; 3],
    /// Whether the world frame is LPS (else RAS).
    pub lps: bool,
    /// Rows x, y, z (mm): columns i, j, k (each axis times its spacing, `t`, `s`, `n`)
    /// and the world position of the image's centre (`p`).
    pub axes_and_centre: [[f32; 4]; 3],
    /// The voxels, `i` fastest, then `j`, then `k` (shared: sending clones no voxel).
    pub voxels: Arc<[i16]>,
}

impl Image {
    /// The voxel count its size gives.
    pub fn voxel_count(size: [u16; 3]) -> usize {
        size.iter().map(|&n| n as usize).product()
    }

    /// An image from its IJK-to-world matrix (rows x, y, z; the last column the world
    /// position of voxel (0, 0, 0), mm).
    pub fn from_ijk_to_world(
        size: [u16; 3],
        lps: bool,
        m: &[[f64; 4]; 3],
        voxels: Arc<[i16]>,
    ) -> Self {
        let h = half(size);
        let axes_and_centre = std::array::from_fn(|r| {
            let c = m[r][3] + m[r][0] * h[0] + m[r][1] * h[1] + m[r][2] * h[2];
            [m[r][0] as f32, m[r][1] as f32, m[r][2] as f32, c as f32]
        });
        Self {
            size,
            lps,
            axes_and_centre,
            voxels,
        }
    }

    /// An image of CT numbers (HU, `i` fastest) on a grid of `dims` voxels with the
    /// IJK-to-world matrix `m`: HU rounded to `int16` (clamped to its range). A grid of more
    /// than 65535 voxels along an axis does not fit the message.
    pub fn from_hu(
        dims: [usize; 3],
        lps: bool,
        m: &[[f64; 4]; 3],
        hu: &[f32],
    ) -> Result<Self, String> {
        let mut size = [0u16; 3];
        for (s, &n) in size.iter_mut().zip(&dims) {
            *s = u16::try_from(n).map_err(|_| {
                format!("{n} voxels along an axis do not fit an IMAGE (at most 65535)")
            })?;
        }
        if hu.len() != Self::voxel_count(size) {
            return Err(format!("{} values for {dims:?} voxels", hu.len()));
        }
        let voxels = hu
            .iter()
            .map(|&v| v.round().clamp(i16::MIN as f32, i16::MAX as f32) as i16)
            .collect();
        Ok(Self::from_ijk_to_world(size, lps, m, voxels))
    }

    /// The IJK-to-world matrix (rows x, y, z; the last column the world position of
    /// voxel (0, 0, 0), mm).
    pub fn ijk_to_world(&self) -> [[f64; 4]; 3] {
        let h = half(self.size);
        std::array::from_fn(|r| {
            let a = self.axes_and_centre[r].map(f64::from);
            [
                a[0],
                a[1],
                a[2],
                a[3] - (a[0] * h[0] + a[1] * h[1] + a[2] * h[2]),
            ]
        })
    }
}

/// The voxel coordinates of the centre, `(size - 1) / 2`.
fn half(size: [u16; 3]) -> [f64; 3] {
    size.map(|n| (f64::from(n) - 1.0) / 2.0)
}

fn be16(b: &[u8]) -> u16 {
    u16::from_be_bytes([b[0], b[1]])
}

fn be_f32(b: &[u8]) -> f32 {
    f32::from_be_bytes([b[0], b[1], b[2], b[3]])
}

/// Appends the IMAGE content of `img` to `out` (big-endian voxels).
pub fn encode_image(img: &Image, out: &mut Vec<u8>) {
    out.reserve(IMAGE_HEADER_SIZE + 2 * img.voxels.len());
    out.extend_from_slice(&1u16.to_be_bytes());
    out.extend_from_slice(&[1, 4, 1, if img.lps { 2 } else { 1 }]);
    for n in img.size {
        out.extend_from_slice(&n.to_be_bytes());
    }
    for col in 0..4 {
        for row in &img.axes_and_centre {
            out.extend_from_slice(&row[col].to_be_bytes());
        }
    }
    out.extend_from_slice(&[0u8; 6]);
    for n in img.size {
        out.extend_from_slice(&n.to_be_bytes());
    }
    for v in img.voxels.iter() {
        out.extend_from_slice(&v.to_be_bytes());
    }
}

/// Decodes IMAGE content (a whole scalar `int16` volume), or says why it is refused (the
/// codec reports it as a malformed IMAGE body).
pub fn decode_image(c: &[u8]) -> Result<Image, &'static str> {
    if c.len() < IMAGE_HEADER_SIZE {
        return Err("shorter than the 72-byte image header");
    }
    if be16(c) != 1 {
        return Err("image header version is not 1");
    }
    let (components, scalar, endian, coordinate) = (c[2], c[3], c[4], c[5]);
    if components != 1 {
        return Err("only scalar images (one component) are read");
    }
    if scalar != 4 {
        return Err("only int16 voxels (scalar type 4) are read");
    }
    let big = match endian {
        1 => true,
        2 => false,
        _ => return Err("endian is neither 1 (big) nor 2 (little)"),
    };
    let lps = match coordinate {
        1 => false,
        2 => true,
        _ => return Err("coordinate is neither 1 (RAS) nor 2 (LPS)"),
    };
    let size = [be16(&c[6..]), be16(&c[8..]), be16(&c[10..])];
    let f: [f32; 12] = std::array::from_fn(|i| be_f32(&c[12 + 4 * i..]));
    if f.iter().any(|x| !x.is_finite()) {
        return Err("matrix not finite");
    }
    let offset = [be16(&c[60..]), be16(&c[62..]), be16(&c[64..])];
    let sub = [be16(&c[66..]), be16(&c[68..]), be16(&c[70..])];
    if offset != [0; 3] || sub != size {
        return Err("subvolumes are not read");
    }
    let data = &c[IMAGE_HEADER_SIZE..];
    if data.len() != 2 * Image::voxel_count(size) {
        return Err("voxel data does not match the size");
    }
    let voxels: Arc<[i16]> = data
        .chunks_exact(2)
        .map(|b| {
            if big {
                i16::from_be_bytes([b[0], b[1]])
            } else {
                i16::from_le_bytes([b[0], b[1]])
            }
        })
        .collect();
    let axes_and_centre = std::array::from_fn(|row| std::array::from_fn(|col| f[3 * col + row]));
    Ok(Image {
        size,
        lps,
        axes_and_centre,
        voxels,
    })
}
