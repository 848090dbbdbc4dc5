//! The scan of a CT session as an OpenIGTLink IMAGE (`int16` HU, LPS), as a client gets
//! it with `GET_IMAGE` or at START_UP.

use igtl::{Body, DeviceName, Image, Message, Timestamp};
use imaging::volume::Volume;

/// The device name of the scan's IMAGE.
pub const IMAGE_DEVICE: &str = "CT";

/// The scan as an IMAGE message named [`IMAGE_DEVICE`]: HU rounded to `int16` (clamped to
/// its range), the grid's IJK-to-LPS matrix. A grid of more than 65535 voxels along an
/// axis does not fit the message.
pub fn volume_message(v: &Volume) -> Result<Message, String> {
    let a = v.grid.affine();
    let ijk_to_world = std::array::from_fn(|r| std::array::from_fn(|c| a[(r, c)]));
    let img = Image::from_hu(v.grid.dims, true, &ijk_to_world, &v.data)
        .map_err(|e| format!("the scan: {e}"))?;
    Ok(Message {
        device: DeviceName::new(IMAGE_DEVICE),
        timestamp: Timestamp::default(),
        body: Body::Image(img),
    })
}

/// The bytes an IMAGE message takes on the wire.
pub fn wire_size(m: &Message) -> usize {
    match &m.body {
        Body::Image(img) => {
            igtl::codec::HEADER_SIZE + igtl::image::IMAGE_HEADER_SIZE + 2 * img.voxels.len()
        }
        _ => igtl::codec::HEADER_SIZE,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use imaging::volume::Grid;
    use nalgebra::{Matrix3, Vector3};

    #[test]
    fn the_scan_goes_out_with_its_geometry_and_rounded_hu() {
        let mut g = Grid::axis_aligned([4, 3, 2], [0.7, 0.8, 2.5], [-10.0, 20.0, 480.0]);
        g.direction = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let mut v = Volume::filled(g.clone(), -1000.0);
        v.data[g.index(3, 2, 1)] = 40.6;
        v.data[g.index(1, 0, 0)] = -3024.0;
        v.data[g.index(0, 1, 0)] = 1e6;
        let m = volume_message(&v).expect("fits");
        let mut b = Vec::new();
        assert_eq!(igtl::codec::encode(&m, &mut b), wire_size(&m));
        let Body::Image(img) = igtl::codec::decode(&b).expect("ok").expect("whole").0.body else {
            panic!("not an image");
        };
        assert_eq!(img.size, [4, 3, 2]);
        assert!(img.lps);
        assert_eq!(img.voxels[g.index(3, 2, 1)], 41);
        assert_eq!(img.voxels[g.index(1, 0, 0)], -3024);
        assert_eq!(img.voxels[g.index(0, 1, 0)], i16::MAX);
        // Voxel (i, j, k) is where the grid has it.
        let m = img.ijk_to_world();
        for ijk in [[0.0, 0.0, 0.0], [3.0, 2.0, 1.0], [1.0, 2.0, 0.0]] {
            let want = g.to_lps(&Vector3::from(ijk));
            for r in 0..3 {
                let got = m[r][3] + m[r][0] * ijk[0] + m[r][1] * ijk[1] + m[r][2] * ijk[2];
                assert!((got - want[r]).abs() < 1e-3, "{ijk:?}: {got} vs {want}");
            }
        }
    }
}
