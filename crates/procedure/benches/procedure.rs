//! Needle localisation on a 512 x 512 x 300 check scan, and receiving a 300-slice series
//! over loopback (docs/BENCHMARKS.md, "Procedure").

use criterion::{Criterion, criterion_group, criterion_main};
use dicom_node::{NodeConfig, StorageNode, store_files};
use imaging::io::dicom::{WriteOptions, write_series};
use imaging::needle::{NeedleOptions, locate_needle};
use nalgebra::Vector3;
use procedure::scanner::{Anatomy, ScanContents, ScannerSettings, check_scan, polyline};
use std::time::Duration;

fn scan_300() -> imaging::Volume {
    let s = ScannerSettings::default();
    // 300 slices of 1.25 mm: 375 mm of the trunk.
    let an = Anatomy::new(&s, [320.0, 320.0 + 299.0 * 1.25]);
    let needle = polyline(
        &[
            Vector3::new(-25.0, -140.0, 610.0),
            Vector3::new(-38.9, -97.4, 599.7),
            Vector3::new(-70.0, -50.0, 578.0),
        ],
        0.635,
    );
    check_scan(
        &an,
        &s,
        &ScanContents {
            nodule: Some(([-85.0, -30.0, 570.0], 5.0)),
            metal: needle,
            ..ScanContents::default()
        },
        0..300,
        1,
    )
}

fn localisation(c: &mut Criterion) {
    let vol = scan_300();
    assert_eq!(vol.grid.dims, [512, 512, 300]);
    let o = NeedleOptions::default();
    assert!(locate_needle(&vol, None, &o).found);
    let mut g = c.benchmark_group("procedure");
    g.sample_size(10);
    g.bench_function("locate_needle_512x512x300", |b| {
        b.iter(|| locate_needle(&vol, None, &o))
    });
    // Receiving: the series written once, sent and handed on per iteration.
    let tmp = std::env::temp_dir().join(format!("ctbot-bench-recv-{}", std::process::id()));
    let files = write_series(&vol, &tmp.join("src"), &WriteOptions::default()).expect("series");
    drop(vol);
    let mut cfg = NodeConfig::new("CTBOT", &tmp.join("recv"));
    cfg.timeout = Duration::from_secs(30);
    let node = StorageNode::bind("127.0.0.1:0", cfg).expect("node").spawn();
    let addr = node.addr().to_string();
    g.measurement_time(Duration::from_secs(30));
    g.bench_function("receive_300_slices_loopback", |b| {
        b.iter(|| {
            store_files(&addr, "SCANNER", "CTBOT", &files).expect("store");
            let (s, _) = node.next_series(Duration::from_secs(60));
            assert_eq!(s.expect("series").instances, 300);
        })
    });
    g.finish();
    let _ = std::fs::remove_dir_all(&tmp);
}

criterion_group!(benches, localisation);
criterion_main!(benches);
