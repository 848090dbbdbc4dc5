//! The command line: help, the config file's unknown keys, readable output.

use collision::cli::{Args, FileConfig};
use collision::report::{human_number, summary_text};
use collision::workspace::WorkspaceSummary;

#[test]
fn flags_parse_and_bad_ones_are_refused() {
    use clap::Parser;
    use clap::error::ErrorKind;
    let help = Args::try_parse_from(["ctbot workspace", "--help"]).expect_err("help");
    assert_eq!(help.kind(), ErrorKind::DisplayHelp);
    let text = help.render().to_string();
    assert!(text.contains("Usage: ctbot workspace [OPTIONS]"), "{text}");
    assert!(text.contains("--scene <SCENE>"), "{text}");
    assert_eq!(
        Args::try_parse_from(["ctbot workspace", "--bogus"])
            .expect_err("bogus")
            .kind(),
        ErrorKind::UnknownArgument
    );
    assert!(Args::try_parse_from(["ctbot workspace", "-n", "10"]).is_ok());
}

#[test]
fn unknown_keys_are_refused_with_their_key_path() {
    for (text, path, key, line) in [
        (
            "[scene.bore]\nradius = 0.3\nradiu = 0.3\n",
            "scene.bore.radiu",
            "radiu",
            3,
        ),
        ("[workspace]\nsample = 5\n", "workspace.sample", "sample", 2),
        (
            "[scene.robot.model]\nbogus = 1\n",
            "scene.robot.model.bogus",
            "bogus",
            2,
        ),
        (
            "[scene.patient]\nkind = \"mesh\"\npath = \"body.stl\"\nunits = \"mm\"\n",
            "scene.patient.units",
            "units",
            1,
        ),
        (
            "[scene.patient]\nkind = \"mird\"\nskin_res = 0.01\n",
            "scene.patient.skin_res",
            "skin_res",
            1,
        ),
        ("[scen.bore]\nradius = 0.3\n", "scen", "scen", 1),
    ] {
        // (Inside the tagged `[scene.patient]` table the line is the table's.)
        let e = FileConfig::parse(text).expect_err(text);
        assert_eq!(e.path, path, "{e}");
        assert!(e.message.contains(&format!("unknown field `{key}`")), "{e}");
        assert_eq!(e.line, Some(line), "{e}");
        assert!(
            e.to_string().starts_with(&format!("{path}: unknown field")),
            "{e}"
        );
    }
    // Known keys parse, the rest takes the defaults.
    let fc = FileConfig::parse("[scene.bore]\nradius = 0.35\n[workspace]\nsamples = 5\n")
        .expect("parses");
    assert_eq!((fc.scene.bore.radius, fc.workspace.samples), (0.35, 5));
    assert_eq!(fc.scene.table, FileConfig::default().scene.table);
}

#[test]
fn the_printed_config_has_a_matrix_row_per_line_and_reads_back() {
    let text = FileConfig::default().to_toml().expect("toml");
    let start = text.find("mixing = [\n").expect("the mixing matrix");
    let rows: Vec<&str> = text[start..].lines().skip(1).take(7).collect();
    for r in &rows {
        assert!(r.starts_with("    [") && r.ends_with("],"), "{r}");
        assert_eq!(r.matches(',').count(), 7, "{r}");
    }
    assert_eq!(text[start..].lines().nth(8), Some("]"));
    assert_eq!(
        FileConfig::parse(&text).expect("reads back"),
        FileConfig::default()
    );
}

#[test]
fn human_output_has_no_inf_nan_or_negative_zero() {
    assert_eq!(human_number(-0.0, 1), "0.0");
    assert_eq!(human_number(-0.04, 1), "0.0");
    assert_eq!(human_number(-1.26, 1), "-1.3");
    assert_eq!(human_number(f64::INFINITY, 1), "none");
    assert_eq!(human_number(f64::NAN, 2), "none");
    let nothing = WorkspaceSummary {
        samples: 0,
        colliding: 0,
        colliding_self: 0,
        colliding_bore: 0,
        colliding_table: 0,
        colliding_patient: 0,
        colliding_share: f64::NAN,
        free_near_skin: 0,
        vertices: 8,
        vertices_reachable: 0,
        vertices_over_lungs: 3,
        vertices_over_lungs_reachable: 0,
        over_lungs_reachable_share: 0.0,
        over_lungs_mean_directions: -0.0,
        max_directions: 0,
        direction_bins: 71,
        seconds: 0.0,
        samples_per_second: f64::INFINITY,
        threads: 2,
    };
    let text = summary_text(&nothing);
    for bad in ["inf", "NaN", "-0"] {
        assert!(!text.contains(bad), "{bad} in {text}");
    }
    assert!(
        text.contains("over the lungs     3 vertices, none reached"),
        "{text}"
    );
    assert!(
        text.contains("none samples/s") && text.contains("none (no samples)"),
        "{text}"
    );
    let reached = WorkspaceSummary {
        samples: 10,
        colliding: 4,
        colliding_share: 0.4,
        vertices_over_lungs_reachable: 2,
        over_lungs_reachable_share: 2.0 / 3.0,
        over_lungs_mean_directions: 3.5,
        samples_per_second: 100.0,
        ..nothing
    };
    let text = summary_text(&reached);
    assert!(text.contains("colliding          40.0 %"), "{text}");
    assert!(
        text.contains("3 vertices, 66.7 % reachable, mean 3.5 of 71 directions"),
        "{text}"
    );
}
