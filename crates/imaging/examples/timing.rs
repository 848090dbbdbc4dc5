//! Prints the time of each step of the pipeline on the synthetic CT.
use std::time::Instant;
fn main() {
    let t = Instant::now();
    let (v, _) = imaging::synth::mird_ct(&imaging::synth::SynthCt::default());
    println!("synth {:?} dims {:?}", t.elapsed(), v.grid.dims);
    let t = Instant::now();
    let s = imaging::segment(&v, &Default::default()).expect("seg");
    println!("segment {:?}", t.elapsed());
    let pl = imaging::Placement::nominal(
        &s,
        Some(&nalgebra::Vector3::new(-85.0, -30.0, 570.0)),
        &Default::default(),
    );
    println!("placement {:?}", pl.translation);
    for (m, st) in [(&s.body, 5.0), (&s.lungs, 5.0), (&s.bone, 2.5)] {
        let t = Instant::now();
        let (mesh, _) = imaging::surface::mask_surface(m, st, |p| pl.to_scene(p)).expect("mesh");
        println!("mesh {} tris {:?}", mesh.len(), t.elapsed());
    }
    let cfg = collision::scene::SceneConfig::default();
    let (st, _) = imaging::patient::ct_structures(&s, &pl, &Default::default()).expect("st");
    let t = Instant::now();
    let scene = collision::scene::Scene::from_structures(&cfg, st).expect("scene");
    println!("scene {:?}", t.elapsed());
    let model = kinematics::RobotModel::new(cfg.robot.model).expect("model");
    let t = Instant::now();
    let r = imaging::plan(
        &v,
        &s,
        &pl,
        &scene,
        &model,
        &nalgebra::Vector3::new(-85.0, -30.0, 570.0),
        -1500.0,
        &Default::default(),
    );
    println!("plan {:?}", t.elapsed());
    match r {
        Ok(r) => println!(
            "{} plans, {:?} cone {:?}",
            r.plans.len(),
            r.rejected,
            r.cone
        ),
        Err(e) => println!("{e}"),
    }
}
