//! The simulated arm's public behaviour: actions move the TCP by their deltas within
//! limits, the gripper moves at a finite speed, bad input is refused without change, and
//! the same seed gives the same episode.

use mowam::robot_model::kinematics as kin;
use mowam::sim::{SimArm, SimConfig, SimError, ACTION_DIM};
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn sim() -> SimArm {
    SimArm::new(SimConfig::default()).unwrap()
}

fn within_limits(q: &[f64; 7]) -> bool {
    (0..7).all(|i| q[i] >= kin::JOINT_LOWER[i] - 1e-12 && q[i] <= kin::JOINT_UPPER[i] + 1e-12)
}

#[test]
fn home_state_layout() {
    let s = sim().state();
    assert!(
        (s[0] - 0.3069).abs() < 1e-3 && s[1].abs() < 1e-6 && (s[2] - 0.4869).abs() < 1e-3,
        "{s:?}"
    );
    assert!((s[3] - std::f32::consts::PI).abs() < 1e-4 && s[4].abs() < 1e-4 && s[5].abs() < 1e-4);
    // Open gripper: each finger 0.04 m from the centre, left positive, right negative.
    assert_eq!((s[6], s[7]), (0.04, -0.04));
    assert_eq!(sim().joints(), kin::HOME);
    // Reporting in a world frame where the base stands elsewhere only shifts xyz.
    let shifted = SimArm::new(SimConfig {
        state_frame_base: [-0.36, 0.0, 0.56],
        ..SimConfig::default()
    })
    .unwrap()
    .state();
    assert!((shifted[0] - (s[0] - 0.36)).abs() < 1e-6 && (shifted[2] - (s[2] + 0.56)).abs() < 1e-6);
    assert_eq!(shifted[3..], s[3..]);
}

#[test]
fn small_deltas_move_the_tcp_by_that_delta() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut sim = sim();
    for _ in 0..300 {
        let d: [f32; 6] = std::array::from_fn(|i| {
            if i < 3 {
                rng.random_range(-0.01..0.01)
            } else {
                rng.random_range(-0.03..0.03)
            }
        });
        let before = sim.tcp_pose();
        let report = sim
            .apply_action(&[d[0], d[1], d[2], d[3], d[4], d[5], 0.0])
            .unwrap();
        let after = sim.tcp_pose();
        let moved = after.translation.vector - before.translation.vector;
        let want = Vector3::new(d[0], d[1], d[2]).cast::<f64>();
        let turned = after.rotation * before.rotation.inverse();
        let want_turn =
            UnitQuaternion::from_scaled_axis(Vector3::new(d[3], d[4], d[5]).cast::<f64>());
        if !report.joint_limited {
            assert!((moved - want).norm() < 5e-4, "moved {moved} wanted {want}");
            assert!(turned.angle_to(&want_turn) < 2e-3);
            assert!(report.position_error < 5e-4 && report.rotation_error < 2e-3);
        }
        assert!(within_limits(&sim.joints()));
        // Random walk with a pull back so the TCP stays in the workspace.
        let home = kin::tcp_pose(&kin::HOME);
        if (after.translation.vector - home.translation.vector).norm() > 0.15
            || after.rotation.angle_to(&home.rotation) > 0.5
        {
            sim.reset(0);
        }
    }
}

#[test]
fn joint_limits_and_velocity_limits_hold_under_large_actions() {
    let mut sim = sim();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let dt = sim.dt();
    for _ in 0..400 {
        let a: [f32; ACTION_DIM] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let before = sim.joints();
        sim.apply_action(&a).unwrap();
        let after = sim.joints();
        assert!(within_limits(&after), "{after:?}");
        for i in 0..7 {
            assert!((after[i] - before[i]).abs() <= kin::JOINT_VELOCITY[i] * dt + 1e-9);
        }
    }
    // Pushing straight out far past the reach ends pinned, not panicking.
    for _ in 0..100 {
        sim.apply_action(&[0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
    }
    assert!(within_limits(&sim.joints()));
}

#[test]
fn gripper_moves_at_finite_speed_and_state_reports_fingers() {
    let mut sim = sim();
    let close = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    sim.apply_action(&close).unwrap();
    let w1 = sim.gripper_width();
    assert!((0.08 - w1 - 0.1 * sim.dt()).abs() < 1e-9, "{w1}");
    for _ in 0..40 {
        sim.apply_action(&close).unwrap();
    }
    assert_eq!(sim.gripper_width(), 0.0);
    let s = sim.state();
    assert_eq!((s[6], s[7]), (0.0, 0.0));
    // Half command: half open.
    for _ in 0..40 {
        sim.apply_action(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .unwrap();
    }
    assert!((sim.gripper_width() - 0.04).abs() < 1e-9);
    let s = sim.state();
    assert!((s[6] - 0.02).abs() < 1e-7 && (s[7] + 0.02).abs() < 1e-7);
}

#[test]
fn hold_moves_nothing_but_counts_a_tick() {
    let mut sim = sim();
    sim.apply_action(&[0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        .unwrap();
    let (q, w, objects) = (sim.joints(), sim.gripper_width(), sim.objects().to_vec());
    sim.hold();
    assert_eq!(
        (sim.joints(), sim.gripper_width(), sim.objects()),
        (q, w, &objects[..])
    );
    assert_eq!(sim.tick(), 2);
}

#[test]
fn bad_actions_are_refused_and_change_nothing() {
    let mut sim = sim();
    let before = (sim.joints(), sim.state(), sim.tick());
    assert_eq!(
        sim.apply_action(&[0.0; 6]),
        Err(SimError::ActionLength {
            got: 6,
            expected: 7
        })
    );
    assert_eq!(
        sim.apply_action(&[0.0; 8]).unwrap_err(),
        SimError::ActionLength {
            got: 8,
            expected: 7
        }
    );
    assert_eq!(
        sim.apply_action(&[]).unwrap_err(),
        SimError::ActionLength {
            got: 0,
            expected: 7
        }
    );
    let nan = [0.01, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert_eq!(
        sim.apply_action(&nan).unwrap_err(),
        SimError::NonFinite {
            what: "action",
            index: 1
        }
    );
    let inf = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, f32::INFINITY];
    assert!(matches!(
        sim.apply_action(&inf),
        Err(SimError::NonFinite { index: 6, .. })
    ));
    assert_eq!((sim.joints(), sim.state(), sim.tick()), before);
    // Errors explain themselves.
    assert!(sim
        .apply_action(&[0.0; 6])
        .unwrap_err()
        .to_string()
        .contains("expected 7"));
}

#[test]
fn bad_configs_are_refused() {
    let with = |f: fn(&mut SimConfig)| {
        let mut c = SimConfig::default();
        f(&mut c);
        SimArm::new(c).err()
    };
    assert!(
        matches!(with(|c| c.views = vec!["agentview".into(), "top".into()]), Some(SimError::UnknownView { name }) if name == "top")
    );
    assert_eq!(with(|c| c.views.clear()), Some(SimError::NoViews));
    assert!(matches!(
        with(|c| c.views = vec!["wrist".into(), "wrist".into()]),
        Some(SimError::DuplicateView { .. })
    ));
    assert!(matches!(
        with(|c| c.height = 0),
        Some(SimError::ImageSize { height: 0, .. })
    ));
    assert!(matches!(
        with(|c| c.width = 0),
        Some(SimError::ImageSize { width: 0, .. })
    ));
    assert!(matches!(
        with(|c| c.width = 1 << 20),
        Some(SimError::ImageSize { .. })
    ));
    assert!(matches!(
        with(|c| c.rate_hz = 0.0),
        Some(SimError::Config {
            field: "rate_hz",
            ..
        })
    ));
    assert!(matches!(
        with(|c| c.rate_hz = f64::NAN),
        Some(SimError::Config { .. })
    ));
    assert!(matches!(
        with(|c| c.cameras.agentview_target = c.cameras.agentview_eye),
        Some(SimError::Config { .. })
    ));
    assert!(matches!(
        with(|c| c.appearance.ambient = 2.0),
        Some(SimError::Config { .. })
    ));
    assert!(matches!(
        with(|c| c.perturbation.camera_position_m = -1.0),
        Some(SimError::Config { .. })
    ));
    assert!(SimError::UnknownView { name: "top".into() }
        .to_string()
        .contains("agentview, wrist"));
}

#[test]
fn any_view_list_and_image_size() {
    for views in [vec!["wrist"], vec!["agentview"], vec!["wrist", "agentview"]] {
        for (h, w) in [(1, 1), (17, 31), (64, 64), (48, 96)] {
            let config = SimConfig {
                views: views.iter().map(|s| s.to_string()).collect(),
                height: h,
                width: w,
                ..SimConfig::default()
            };
            let mut sim = SimArm::new(config).unwrap();
            let mut out = vec![0u8; sim.image_len()];
            assert_eq!(out.len(), views.len() * h * w * 3);
            sim.render(&mut out).unwrap();
            assert_eq!(sim.keypoints().len(), views.len());
            let mut short = vec![0u8; out.len() - 1];
            assert!(matches!(
                sim.render(&mut short),
                Err(SimError::BufferSize { .. })
            ));
        }
    }
}

#[test]
fn set_joints_and_place_object_check_input() {
    let mut sim = sim();
    let mut q = kin::HOME;
    q[3] = 0.5;
    assert!(matches!(
        sim.set_joints(q),
        Err(SimError::JointLimit { joint: 3, .. })
    ));
    q[3] = f64::NAN;
    assert!(matches!(sim.set_joints(q), Err(SimError::NonFinite { .. })));
    assert_eq!(sim.joints(), kin::HOME);
    assert!(matches!(
        sim.place_object(99, 0.5, 0.0, 0.0),
        Err(SimError::ObjectIndex {
            index: 99,
            count: 3
        })
    ));
    assert!(matches!(
        sim.place_object(0, f64::NAN, 0.0, 0.0),
        Err(SimError::NonFinite { .. })
    ));
    sim.place_object(0, 0.5, 0.1, 0.0).unwrap();
    let p = sim.objects()[0].pose.translation.vector;
    assert_eq!((p.x, p.y, p.z), (0.5, 0.1, 0.025));
}

#[test]
fn same_seed_same_episode_different_seed_different_scene() {
    let run = |seed: u64| {
        let mut sim = SimArm::new(SimConfig {
            seed,
            ..SimConfig::default()
        })
        .unwrap();
        let mut frames = Vec::new();
        let mut out = vec![0u8; sim.image_len()];
        for t in 0..10 {
            let a = [0.01, -0.005 * t as f32, 0.0, 0.0, 0.02, 0.0, 1.0];
            sim.apply_action(&a).unwrap();
            sim.render(&mut out).unwrap();
            frames.push(out.clone());
        }
        (frames, sim.state(), sim.objects().to_vec())
    };
    let a = run(7);
    assert_eq!(a, run(7));
    let b = run(8);
    assert_ne!(a.2, b.2);
    assert_ne!(a.0, b.0);
    // reset(seed) on a used sim equals a fresh sim with that seed.
    let mut sim = SimArm::new(SimConfig {
        seed: 1,
        ..SimConfig::default()
    })
    .unwrap();
    sim.apply_action(&[0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        .unwrap();
    sim.reset(7);
    let fresh = SimArm::new(SimConfig {
        seed: 7,
        ..SimConfig::default()
    })
    .unwrap();
    assert_eq!(
        (sim.state(), sim.objects(), sim.tick()),
        (fresh.state(), fresh.objects(), 0)
    );
}

#[test]
fn objects_start_on_the_table_apart() {
    for seed in 0..50 {
        let sim = SimArm::new(SimConfig {
            seed,
            ..SimConfig::default()
        })
        .unwrap();
        let objects = sim.objects();
        assert_eq!(
            objects.iter().map(|o| o.name.as_str()).collect::<Vec<_>>(),
            ["red cube", "blue block", "green ball"]
        );
        for (i, a) in objects.iter().enumerate() {
            let p = a.pose.translation.vector;
            assert!((mowam::sim::PLACEMENT_X[0]..=mowam::sim::PLACEMENT_X[1]).contains(&p.x));
            assert!((p.z - a.shape.rest_height()).abs() < 1e-12 && !a.grasped);
            for b in &objects[..i] {
                let d = (p.xy() - b.pose.translation.vector.xy()).norm();
                assert!(
                    d > a.shape.footprint_radius() + b.shape.footprint_radius(),
                    "seed {seed}"
                );
            }
        }
    }
}

#[test]
fn a_restored_snapshot_renders_like_the_original() {
    let mut config = SimConfig {
        seed: 11,
        ..SimConfig::default()
    };
    config.perturbation.light_angle_rad = 0.3;
    config.perturbation.object_colour = 0.2;
    let mut arm = SimArm::new(config.clone()).unwrap();
    let mut cameras = SimArm::new(SimConfig {
        seed: 0,
        ..config.clone()
    })
    .unwrap();
    let (mut a, mut b) = (vec![0u8; arm.image_len()], vec![0u8; arm.image_len()]);
    for t in 0..15 {
        arm.apply_action(&[
            0.005,
            0.003,
            -0.01,
            0.0,
            0.01,
            0.0,
            if t < 8 { -1.0 } else { 1.0 },
        ])
        .unwrap();
        cameras.restore(&arm.snapshot()).unwrap();
        arm.render(&mut a).unwrap();
        cameras.render(&mut b).unwrap();
        assert_eq!(a, b, "tick {t}");
        assert_eq!(
            (arm.state(), arm.keypoints(), arm.objects()),
            (cameras.state(), cameras.keypoints(), cameras.objects())
        );
    }
    let snap = arm.snapshot();
    assert_eq!(
        (
            snap.seed(),
            snap.tick(),
            snap.joints(),
            snap.object_poses().len()
        ),
        (11, 15, arm.joints(), 3)
    );
    let mut other = SimArm::new(SimConfig {
        objects: vec![],
        ..SimConfig::default()
    })
    .unwrap();
    assert_eq!(
        other.restore(&snap),
        Err(SimError::Snapshot {
            got: 3,
            expected: 0
        })
    );
}
