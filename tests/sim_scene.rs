//! Kinematic interaction: a closing gripper grasps the object between its fingers and
//! carries it; opening drops it on the table; fingers push what they run into.

use mowam::sim::{SimArm, SimConfig, StepReport};
use nalgebra::Vector3;

/// Steps toward a TCP position with at most 1 cm per tick, holding the gripper command.
fn move_to(sim: &mut SimArm, target: [f64; 3], gripper: f32) -> Vec<StepReport> {
    let mut reports = Vec::new();
    for _ in 0..200 {
        let d = Vector3::from(target) - sim.tcp_pose().translation.vector;
        if d.norm() < 5e-4 {
            break;
        }
        let step = if d.norm() > 0.01 {
            d * (0.01 / d.norm())
        } else {
            d
        };
        reports.push(
            sim.apply_action(&[
                step.x as f32,
                step.y as f32,
                step.z as f32,
                0.0,
                0.0,
                0.0,
                gripper,
            ])
            .unwrap(),
        );
    }
    assert!(
        (Vector3::from(target) - sim.tcp_pose().translation.vector).norm() < 2e-3,
        "did not reach {target:?}"
    );
    reports
}

fn repeat(sim: &mut SimArm, n: usize, gripper: f32) -> StepReport {
    let mut last = None;
    for _ in 0..n {
        last = Some(
            sim.apply_action(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, gripper])
                .unwrap(),
        );
    }
    last.unwrap()
}

/// A sim with the red cube at (0.45, 0) and the others out of the way.
fn cube_scene() -> SimArm {
    let mut sim = SimArm::new(SimConfig::default()).unwrap();
    sim.place_object(0, 0.45, 0.0, 0.0).unwrap();
    sim.place_object(1, 0.6, -0.3, 0.0).unwrap();
    sim.place_object(2, 0.6, 0.3, 0.0).unwrap();
    sim
}

#[test]
fn closing_on_a_cube_grasps_carries_and_releases_it() {
    let mut sim = cube_scene();
    move_to(&mut sim, [0.45, 0.0, 0.15], -1.0);
    let reports = move_to(&mut sim, [0.45, 0.0, 0.03], -1.0);
    assert!(
        reports.iter().all(|r| !r.pushed && r.held.is_none()),
        "open fingers straddle the cube"
    );

    let report = repeat(&mut sim, 20, 1.0);
    assert_eq!(report.held, Some(0));
    assert!(sim.objects()[0].grasped);
    // Stopped on the cube's faces (5 cm), not closed.
    assert!(
        (sim.gripper_width() - 0.05).abs() < 1e-6,
        "{}",
        sim.gripper_width()
    );
    assert!((sim.state()[6] - 0.025).abs() < 1e-6);

    // Lift and carry: the cube keeps its place relative to the TCP.
    let in_tcp = |sim: &SimArm| sim.tcp_pose().inverse() * sim.objects()[0].pose;
    let held = in_tcp(&sim);
    move_to(&mut sim, [0.45, 0.1, 0.2], 1.0);
    let now = in_tcp(&sim);
    assert!((now.translation.vector - held.translation.vector).norm() < 1e-9);
    assert!(now.rotation.angle_to(&held.rotation) < 1e-9);
    assert!(sim.objects()[0].pose.translation.z > 0.15);

    // Opening drops it upright on the table below.
    let report = repeat(&mut sim, 1, -1.0);
    assert_eq!(report.held, None);
    let cube = &sim.objects()[0];
    assert!(!cube.grasped);
    let p = cube.pose.translation.vector;
    assert!(
        (p.z - 0.025).abs() < 1e-12 && (p.y - 0.1).abs() < 3e-3,
        "{p}"
    );
}

#[test]
fn closing_on_nothing_closes_fully() {
    let mut sim = cube_scene();
    let report = repeat(&mut sim, 20, 1.0);
    assert_eq!((report.held, sim.gripper_width()), (None, 0.0));
}

#[test]
fn closing_above_an_object_does_not_grasp_it() {
    let mut sim = cube_scene();
    move_to(&mut sim, [0.45, 0.0, 0.12], -1.0);
    let report = repeat(&mut sim, 20, 1.0);
    assert_eq!(report.held, None);
    assert_eq!(sim.gripper_width(), 0.0);
}

#[test]
fn fingers_push_a_block_they_run_into() {
    let mut sim = SimArm::new(SimConfig::default()).unwrap();
    sim.place_object(0, 0.6, -0.3, 0.0).unwrap();
    sim.place_object(1, 0.5, 0.15, 0.0).unwrap();
    sim.place_object(2, 0.6, 0.3, 0.0).unwrap();
    repeat(&mut sim, 20, 1.0);
    move_to(&mut sim, [0.5, 0.0, 0.15], 1.0);
    move_to(&mut sim, [0.5, 0.0, 0.03], 1.0);
    let start = sim.objects()[1].pose.translation.vector;
    let reports = move_to(&mut sim, [0.5, 0.2, 0.03], 1.0);
    assert!(reports.iter().any(|r| r.pushed));
    let end = sim.objects()[1].pose.translation.vector;
    // Pushed along +y ahead of the fingers (finger half thickness 9 mm, block half 22 mm),
    // still resting on the table, barely moved along x.
    assert!(end.y >= 0.2 + 0.009 + 0.022 - 2e-3, "{end}");
    assert!(
        (end.x - start.x).abs() < 5e-3 && (end.z - start.z).abs() < 1e-12,
        "{start} -> {end}"
    );
    assert!(!sim.objects()[1].grasped);
    // The others were not touched.
    assert_eq!(
        sim.objects()[0].pose.translation.vector,
        Vector3::new(0.6, -0.3, 0.025)
    );
}
