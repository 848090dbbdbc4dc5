//! CT import: DICOM series, NRRD and NIfTI written by the project's code and read back,
//! checked against the phantom's analytic geometry; every refusal of a bad series.

use crate::common::{ct, small_ct, temp_dir};
use imaging::io::dicom::{WriteOptions, read_series, write_series};
use imaging::io::nifti::{read_nifti, write_nifti};
use imaging::io::nrrd::{read_nrrd, write_nrrd};
use imaging::synth::PADDING_HU;
use imaging::{ImportError, load_ct};
use indicatif::ProgressBar;
use nalgebra::Vector3;

fn hidden() -> ProgressBar {
    ProgressBar::hidden()
}

#[test]
fn dicom_series_round_trips_and_matches_the_phantom() {
    let (vol, _) = ct();
    let dir = temp_dir("dicom-rt");
    let files = write_series(vol, &dir, &WriteOptions::default()).expect("write");
    assert_eq!(files.len(), vol.grid.dims[2]);
    // A second series in the same folder and a non-DICOM file are ignored.
    let other = small_ct();
    write_series(
        &other,
        &dir,
        &WriteOptions {
            series_uid: "1.2.3.4.99".into(),
            file_prefix: "other".into(),
            ..WriteOptions::default()
        },
    )
    .expect("write other");
    std::fs::write(dir.join("README.txt"), "not DICOM").expect("write");
    let s = read_series(&dir, Some(&WriteOptions::default().series_uid), &hidden()).expect("read");
    assert_eq!(s.skipped, 1);
    assert_eq!(
        s.other_series,
        vec![("1.2.3.4.99".to_string(), other.grid.dims[2])]
    );
    let g = &s.volume.grid;
    assert_eq!(g.dims, vol.grid.dims);
    assert!((g.origin - vol.grid.origin).norm() < 1e-4);
    assert!((g.direction - vol.grid.direction).amax() < 1e-9);
    for a in 0..3 {
        assert!((g.spacing[a] - vol.grid.spacing[a]).abs() < 1e-6);
    }
    // Stored as integers: within half a HU of the written values.
    let worst = s
        .volume
        .data
        .iter()
        .zip(&vol.data)
        .map(|(a, b)| (a - b.round()).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 0.5, "{worst}");
    // Analytic geometry: the lung, rib and trunk voxels where the phantom says.
    let at = |p: [f64; 3]| s.volume.sample(&Vector3::from(p), f32::NAN);
    assert!(at([-85.0, 0.0, 550.0]) < -700.0, "right lung");
    assert!(at([85.0, 0.0, 550.0]) < -700.0, "left lung");
    assert!(at([0.0, 55.0, 400.0]) > 400.0, "spine");
    assert!((at([0.0, -50.0, 400.0]) - 40.0).abs() < 60.0, "soft tissue");
    assert!(
        at([0.0, -150.0, 400.0]) < -900.0,
        "air in front of the chest"
    );
    assert!(at([0.0, 101.25, 400.0]) > 100.0, "couch top shell");
    assert!(at([0.0, 135.0, 400.0]) < -700.0, "couch foam");
    assert_eq!(at([240.0, 240.0, 400.0]), PADDING_HU, "outside the FOV");
    // The unnamed series is the one with the most slices.
    let s2 = read_series(&dir, None, &hidden()).expect("read");
    assert_eq!(s2.series_uid, WriteOptions::default().series_uid);
    // A series that is not there is named with the ones that are.
    let e = read_series(&dir, Some("9.9.9"), &hidden()).expect_err("absent");
    assert!(matches!(e, ImportError::SeriesNotFound { .. }), "{e}");
    assert!(e.to_string().contains("1.2.3.4.99"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn nrrd_plain_gzip_and_nifti_keep_values_and_geometry() {
    let (vol, _) = ct();
    let dir = temp_dir("nrrd");
    // A rotated grid checks that the direction cosines are honoured.
    let mut v = small_ct();
    v.grid.direction = *nalgebra::Rotation3::from_euler_angles(0.05, -0.1, 0.2).matrix();
    for (name, gz) in [("plain.nrrd", false), ("packed.nrrd", true)] {
        let p = dir.join(name);
        write_nrrd(&v, &p, gz).expect("write");
        let back = read_nrrd(&p).expect("read");
        assert_eq!(back.data, v.data, "{name}");
        assert!((back.grid.direction - v.grid.direction).amax() < 1e-7);
        assert!((back.grid.origin - v.grid.origin).norm() < 1e-6);
    }
    let plain = std::fs::metadata(dir.join("plain.nrrd"))
        .expect("meta")
        .len();
    let packed = std::fs::metadata(dir.join("packed.nrrd"))
        .expect("meta")
        .len();
    assert!(packed < plain, "gzip {packed} >= raw {plain}");
    let p = dir.join("v.nii");
    write_nifti(&v, &p).expect("write");
    let back = read_nifti(&p).expect("read");
    assert_eq!(back.data, v.data);
    assert!((back.grid.direction - v.grid.direction).amax() < 1e-5);
    assert!((back.grid.origin - v.grid.origin).norm() < 1e-3);
    // load_ct dispatches on the name; the same LPS point has the same value.
    let p = dir.join("ct.nrrd");
    write_nrrd(vol, &p, true).expect("write");
    let l = load_ct(&p, None, &hidden()).expect("load");
    let q = Vector3::new(-85.0, -30.0, 570.0);
    assert_eq!(l.sample(&q, 0.0), vol.sample(&q, 0.0));
    // A RAS header is converted to LPS.
    let text = std::fs::read(&p).expect("read");
    let head_end = text.windows(2).position(|w| w == b"\n\n").expect("header") + 2;
    let head = String::from_utf8_lossy(&text[..head_end]).to_string();
    let g = &vol.grid;
    let ras = head
        .replace("left-posterior-superior", "right-anterior-superior")
        .replace(
            &format!(
                "space origin: ({:.9},{:.9},{:.9})",
                g.origin.x, g.origin.y, g.origin.z
            ),
            &format!(
                "space origin: ({:.9},{:.9},{:.9})",
                -g.origin.x, -g.origin.y, g.origin.z
            ),
        )
        .replace(
            &format!(
                "({:.9},{:.9},{:.9}) ({:.9},{:.9},{:.9})",
                g.spacing[0], 0.0, 0.0, 0.0, g.spacing[1], 0.0
            ),
            &format!(
                "({:.9},{:.9},{:.9}) ({:.9},{:.9},{:.9})",
                -g.spacing[0], 0.0, 0.0, 0.0, -g.spacing[1], 0.0
            ),
        );
    assert_ne!(ras, head);
    let mut bytes = ras.into_bytes();
    bytes.extend_from_slice(&text[head_end..]);
    let pr = dir.join("ras.nrrd");
    std::fs::write(&pr, bytes).expect("write");
    let r = read_nrrd(&pr).expect("read RAS");
    assert!((r.grid.origin - g.origin).norm() < 1e-6);
    assert!((r.grid.direction - g.direction).amax() < 1e-9);
    std::fs::remove_dir_all(&dir).ok();
}

fn expect_err(dir: &std::path::Path) -> ImportError {
    read_series(dir, None, &hidden()).expect_err("must be refused")
}

#[test]
fn bad_series_are_refused_naming_the_file() {
    let v = small_ct();
    let o = WriteOptions::default();
    // Missing slice.
    let d = temp_dir("missing");
    let files = write_series(&v, &d, &o).expect("write");
    std::fs::remove_file(&files[7]).expect("rm");
    match expect_err(&d) {
        ImportError::MissingSlices { path, missing, .. } => {
            assert_eq!(missing, 1);
            assert_eq!(path, files[8]);
        }
        e => panic!("{e}"),
    }
    // Not a CT.
    let d = temp_dir("mr");
    write_series(
        &v,
        &d,
        &WriteOptions {
            modality: "MR".into(),
            ..o.clone()
        },
    )
    .expect("write");
    let e = expect_err(&d);
    assert!(
        matches!(e, ImportError::NotCt { ref modality, .. } if modality == "MR"),
        "{e}"
    );
    // Gantry tilt: slices shift along the rows.
    let d = temp_dir("tilt");
    write_series(
        &v,
        &d,
        &WriteOptions {
            tilt_shift_mm: 0.5,
            ..o.clone()
        },
    )
    .expect("write");
    match expect_err(&d) {
        ImportError::GantryTilt { angle_deg, .. } => {
            assert!(
                (angle_deg - (0.5f64 / 5.0).atan().to_degrees()).abs() < 0.01,
                "{angle_deg}"
            )
        }
        e => panic!("{e}"),
    }
    // Uneven spacing: one more slice 3.5 mm after the last.
    let d = temp_dir("uneven");
    write_series(&v, &d, &o).expect("write");
    let mut extra = v.clone();
    extra.grid.dims[2] = 1;
    extra.grid.origin.z += v.grid.spacing[2] * (v.grid.dims[2] - 1) as f64 + 3.5;
    extra.data.truncate(v.grid.dims[0] * v.grid.dims[1]);
    let xf = write_series(
        &extra,
        &d,
        &WriteOptions {
            file_prefix: "extra".into(),
            ..o.clone()
        },
    )
    .expect("write");
    match expect_err(&d) {
        ImportError::UnevenSpacing { path, found_mm, .. } => {
            assert_eq!(path, xf[0]);
            assert!((found_mm - 3.5).abs() < 1e-3);
        }
        e => panic!("{e}"),
    }
    // Mixed sizes: the extra slice with other rows/columns.
    let d = temp_dir("mixed");
    write_series(&v, &d, &o).expect("write");
    let mut odd = extra.clone();
    odd.grid.dims = [v.grid.dims[0] / 2, v.grid.dims[1], 1];
    odd.grid.origin.z = v.grid.origin.z + v.grid.spacing[2] * v.grid.dims[2] as f64;
    odd.data.truncate(odd.grid.len());
    let of = write_series(
        &odd,
        &d,
        &WriteOptions {
            file_prefix: "odd".into(),
            ..o.clone()
        },
    )
    .expect("write");
    match expect_err(&d) {
        ImportError::MixedSlices { path, .. } => assert_eq!(path, of[0]),
        e => panic!("{e}"),
    }
    // A compressed transfer syntax (RLE lossless) is refused before decoding.
    let d = temp_dir("rle");
    let files = write_series(&v, &d, &o).expect("write");
    let b = std::fs::read(&files[3]).expect("read");
    let from = b"1.2.840.10008.1.2.1\0";
    let to = b"1.2.840.10008.1.2.5\0";
    let at = b
        .windows(from.len())
        .position(|w| w == from)
        .expect("ts uid");
    let mut b2 = b.clone();
    b2[at..at + from.len()].copy_from_slice(to);
    std::fs::write(&files[3], b2).expect("write");
    match expect_err(&d) {
        ImportError::UnsupportedTransferSyntax { path, uid } => {
            assert_eq!(path, files[3]);
            assert_eq!(uid, "1.2.840.10008.1.2.5");
        }
        e => panic!("{e}"),
    }
    // Duplicate position.
    let d = temp_dir("dup");
    write_series(&v, &d, &o).expect("write");
    let mut dup = extra.clone();
    dup.grid.origin.z = v.grid.origin.z;
    write_series(
        &dup,
        &d,
        &WriteOptions {
            file_prefix: "dup".into(),
            ..o.clone()
        },
    )
    .expect("write");
    assert!(matches!(expect_err(&d), ImportError::DuplicateSlice { .. }));
    // An empty folder and an unknown file type.
    let d = temp_dir("empty");
    assert!(matches!(expect_err(&d), ImportError::NoImages { .. }));
    let f = d.join("x.txt");
    std::fs::write(&f, "x").expect("write");
    assert!(matches!(
        load_ct(&f, None, &hidden()),
        Err(ImportError::UnknownFormat { .. })
    ));
    for n in [
        "missing", "mr", "tilt", "uneven", "mixed", "rle", "dup", "empty",
    ] {
        std::fs::remove_dir_all(temp_dir(n)).ok();
    }
}
