//! The storage node against the project's own store client: a synthetic CT series goes in,
//! the same volume comes out; bad input is refused and the node lives on.

use dicom_node::{NodeConfig, NodeError, NodeEvent, StorageNode, echo, status, store_files};
use imaging::io::dicom::{WriteOptions, write_series};
use imaging::synth::{SynthCt, mird_ct};
use indicatif::ProgressBar;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::Duration;

fn small_ct(dir: &Path) -> (imaging::Volume, Vec<PathBuf>) {
    let o = SynthCt {
        spacing_mm: [5.0, 5.0, 5.0],
        z_range_mm: [540.0, 580.0],
        supersample: 1,
        ..SynthCt::default()
    };
    let (ct, _) = mird_ct(&o);
    let files = write_series(&ct, dir, &WriteOptions::default()).expect("writing the series");
    (ct, files)
}

fn node(out: &Path, allowed: &[&str]) -> dicom_node::NodeHandle {
    let mut cfg = NodeConfig::new("CTBOT", out);
    cfg.allowed_calling = allowed.iter().map(|s| s.to_string()).collect();
    cfg.timeout = Duration::from_secs(5);
    StorageNode::bind("127.0.0.1:0", cfg)
        .expect("binding the node")
        .spawn()
}

#[test]
fn a_series_goes_in_and_loads_the_same() {
    let tmp = tempfile::tempdir().expect("a temporary folder");
    let (ct, files) = small_ct(&tmp.path().join("src"));
    let out = tmp.path().join("out");
    let h = node(&out, &[]);
    let addr = h.addr().to_string();
    echo(&addr, "SCANNER", "CTBOT").expect("C-ECHO");
    let rep = store_files(&addr, "SCANNER", "CTBOT", &files).expect("C-STORE");
    assert_eq!(rep.instances, files.len());
    let (s, _) = h.next_series(Duration::from_secs(10));
    let s = s.expect("a series");
    assert_eq!(s.series_uid, WriteOptions::default().series_uid);
    assert_eq!(s.instances, files.len());
    assert_eq!(s.calling_ae, "SCANNER");
    assert_eq!(s.dir, out.join(&s.series_uid));
    // Owner-only files and folder.
    let mode = std::fs::metadata(&s.dir)
        .expect("the series folder")
        .permissions()
        .mode()
        & 0o777;
    assert_eq!(mode, 0o700);
    for e in std::fs::read_dir(&s.dir).expect("the series folder") {
        let m = e
            .expect("an entry")
            .metadata()
            .expect("its metadata")
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(m, 0o600);
    }
    let back =
        imaging::load_ct(&s.dir, None, &ProgressBar::hidden()).expect("loading the stored series");
    assert_eq!(back.grid.dims, ct.grid.dims);
    assert!((back.grid.origin - ct.grid.origin).norm() < 1e-4);
    let worst = back
        .data
        .iter()
        .zip(&ct.data)
        .map(|(a, b)| (a - b.round().clamp(-3024.0, 31743.0)).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 0.5, "largest HU difference {worst}");
}

#[test]
fn bad_input_is_refused_and_the_node_lives_on() {
    let tmp = tempfile::tempdir().expect("a temporary folder");
    let (_, files) = small_ct(&tmp.path().join("src"));
    let out = tmp.path().join("out");
    let h = node(&out, &["SCANNER"]);
    let addr = h.addr().to_string();
    // Unknown calling AE title.
    let e = echo(&addr, "INTRUDER", "CTBOT").expect_err("an unknown calling title is refused");
    assert!(matches!(e, NodeError::Association { .. }), "{e}");
    // Wrong called AE title.
    assert!(echo(&addr, "SCANNER", "OTHER").is_err());
    // A truncated data set: the file's pixel data cut short.
    let bad = tmp.path().join("bad.dcm");
    let bytes = std::fs::read(&files[0]).expect("a slice");
    std::fs::write(&bad, &bytes[..bytes.len() - 20_000]).expect("the cut slice");
    match store_files(&addr, "SCANNER", "CTBOT", &[bad]) {
        // The client itself may refuse to read the cut file; when it sends, the node refuses.
        Err(NodeError::Refused { status: s, .. }) => {
            assert!(
                s == status::CANNOT_UNDERSTAND || s == status::DATASET_MISMATCH,
                "{s:#x}"
            )
        }
        Err(NodeError::File { .. }) => {}
        other => panic!("{other:?}"),
    }
    // The node lives on: a good series goes in.
    let rep = store_files(&addr, "SCANNER", "CTBOT", &files).expect("C-STORE");
    assert_eq!(rep.instances, files.len());
    let (s, events) = h.next_series(Duration::from_secs(10));
    assert_eq!(s.expect("a series").instances, files.len());
    assert!(
        events
            .iter()
            .any(|e| matches!(e, NodeEvent::Rejected { .. })),
        "{events:?}"
    );
}

#[test]
fn bad_configuration_is_refused() {
    let tmp = tempfile::tempdir().expect("a temporary folder");
    for t in ["", "WAY_TOO_LONG_AE_TITLE", "BAD\\TITLE"] {
        let cfg = NodeConfig::new(t, tmp.path());
        assert!(matches!(
            StorageNode::bind("127.0.0.1:0", cfg),
            Err(NodeError::Config(_))
        ));
    }
}
