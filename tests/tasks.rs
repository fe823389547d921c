//! The tasks' success tests, the scripted expert, and the demonstrations `collect` records.

use mowam::{
    commands::collect::{random_start, record_episode, sim_config},
    robot_model::kinematics::{self, IkOptions},
    sim::{motion, SimArm},
    tasks::{
        reach_point, Expert, Task, TaskMonitor, GRASP_HEIGHT, HELD_BONUS, LIFT_HEIGHT,
        PUSH_DISTANCE, PUSH_HEIGHT, REACH_TOLERANCE,
    },
};
use nalgebra::{Isometry3, Translation3};

fn sim(seed: u64) -> SimArm {
    let mut s = SimArm::new(sim_config(64, seed)).unwrap();
    s.reset(seed);
    s
}

/// Puts the TCP at `p` (base frame) with the current orientation, by IK.
fn put_tcp(sim: &mut SimArm, p: [f64; 3]) {
    let target = Isometry3::from_parts(Translation3::from(p), sim.tcp_pose().rotation);
    let ik = kinematics::solve_ik(&sim.joints(), &target, &IkOptions::default());
    assert!(ik.converged, "IK did not reach {p:?}");
    sim.set_joints(ik.q).unwrap();
}

#[test]
fn nothing_is_done_at_reset() {
    for seed in 0..20 {
        let s = sim(seed);
        for task in Task::ALL {
            let m = TaskMonitor::new(task, &s).unwrap();
            assert!(!m.is_done_now(&s), "{task} done at reset, seed {seed}");
        }
    }
}

#[test]
fn reach_needs_the_named_object() {
    for task in [Task::ReachRedCube, Task::ReachGreenBall] {
        let mut s = sim(3);
        let mut m = TaskMonitor::new(task, &s).unwrap();
        let own = reach_point(&s, task.object_index(&s).unwrap());
        let other_task = if task == Task::ReachRedCube {
            Task::ReachGreenBall
        } else {
            Task::ReachRedCube
        };
        let other = reach_point(&s, other_task.object_index(&s).unwrap());
        put_tcp(&mut s, other);
        assert!(!m.update(&s), "{task}: the other object's point counted");
        // Just outside the tolerance, then inside it.
        put_tcp(&mut s, [own[0], own[1], own[2] + REACH_TOLERANCE + 0.01]);
        assert!(!m.update(&s), "{task}: too high counted");
        put_tcp(&mut s, [own[0] + 0.01, own[1], own[2]]);
        assert!(m.update(&s), "{task}: reaching the point did not count");
        // Success is latched.
        put_tcp(&mut s, other);
        assert!(m.update(&s) && !m.is_done_now(&s));
    }
}

#[test]
fn push_counts_only_far_enough_to_the_left() {
    let mut s = sim(5);
    let task = Task::PushBlueBlockLeft;
    let i = task.object_index(&s).unwrap();
    let m = TaskMonitor::new(task, &s).unwrap();
    let p = s.objects()[i].pose.translation.vector;
    s.place_object(i, p.x, p.y - 0.1, 0.0).unwrap();
    assert!(!m.is_done_now(&s), "pushed right counted");
    s.place_object(i, p.x, p.y + PUSH_DISTANCE * 0.5, 0.0)
        .unwrap();
    assert!(!m.is_done_now(&s), "half way counted");
    s.place_object(i, p.x + 0.02, p.y + PUSH_DISTANCE + 0.005, 1.0)
        .unwrap();
    assert!(m.is_done_now(&s), "far enough left did not count");
}

#[test]
fn expert_solves_every_task_and_the_records_are_consistent() {
    let config = sim_config(64, 0);
    for task in Task::ALL {
        for seed in [11u64, 12, 13] {
            let e = record_episode(task, &config, seed, 0.5).unwrap();
            let t = e.action.nrows();
            assert_eq!(t as u64, task.episode_steps());
            assert!(e.success_tick.is_some(), "{task} failed, seed {seed}");
            assert_eq!(e.images.shape(), &[t, 2, 64, 64, 3]);
            assert_eq!(e.keypoints.shape(), &[t + 1, 2, 3, 2]);
            assert_eq!(e.motion.shape(), &[t, 2, 10]);
            // Motion is the Sec. III-B quantity of consecutive keypoints.
            for step in [0, t / 2, t - 1] {
                for v in 0..2 {
                    let kp = |i: usize| mowam::sim::ViewKeypoints {
                        left: [e.keypoints[[i, v, 0, 0]], e.keypoints[[i, v, 0, 1]]],
                        right: [e.keypoints[[i, v, 1, 0]], e.keypoints[[i, v, 1, 1]]],
                        palm: [e.keypoints[[i, v, 2, 0]], e.keypoints[[i, v, 2, 1]]],
                        valid: true,
                    };
                    let want = motion(&kp(step), &kp(step + 1));
                    for (c, w) in want.iter().enumerate() {
                        assert!((e.motion[[step, v, c]] - w).abs() < 1e-4);
                    }
                }
            }
            // The state after an action is the state before it plus the commanded move:
            // actions are TCP deltas, as the pipeline executes them.
            let mut worst = 0.0f32;
            for step in 0..t - 1 {
                for d in 0..3 {
                    let moved = e.state[[step + 1, d]] - e.state[[step, d]];
                    worst = worst.max((moved - e.action[[step, d]]).abs());
                }
            }
            assert!(
                worst < 2e-3,
                "{task}: state moved {worst} m off the actions"
            );
            // The images show something that changes over the episode.
            assert_ne!(
                e.images.index_axis(ndarray::Axis(0), 0),
                e.images.index_axis(ndarray::Axis(0), t - 1)
            );
        }
    }
}

#[test]
fn the_push_moves_the_block_and_the_reaches_leave_objects_alone() {
    let config = sim_config(64, 0);
    for task in Task::ALL {
        let e = record_episode(task, &config, 21, 1.0).unwrap();
        let s = sim(21);
        let i = task.object_index(&s).unwrap();
        let last = e.objects.shape()[0] - 1;
        let dy = e.objects[[last, i, 1]] - e.objects[[0, i, 1]];
        match task {
            Task::PushBlueBlockLeft => assert!(f64::from(dy) >= PUSH_DISTANCE, "moved {dy}"),
            Task::PickUpRedCube => {
                let dz = e.objects[[last, i, 2]] - e.objects[[0, i, 2]];
                assert!(f64::from(dz) >= LIFT_HEIGHT, "lifted {dz}");
            }
            _ => assert!(dy.abs() < 1e-6, "{task} moved its object by {dy}"),
        }
    }
}

/// Runs the expert on `task` for its episode length without rendering, starting as
/// `collect` does (away from home in half the seeds), with `tweak` applied to every action.
/// Returns the monitor and the sim at the end.
fn run_expert(task: Task, seed: u64, tweak: impl Fn(&mut [f32; 7])) -> (TaskMonitor, SimArm) {
    let mut s = sim(seed);
    random_start(&mut s, seed, 0.5).unwrap();
    let mut expert = Expert::new(task, &s, seed).unwrap();
    let mut m = TaskMonitor::new(task, &s).unwrap();
    for _ in 0..task.episode_steps() {
        let mut a = expert.act(&s);
        tweak(&mut a);
        s.apply_action(&a).unwrap();
        m.update(&s);
    }
    (m, s)
}

#[test]
fn the_pick_expert_lifts_the_cube_in_every_seed() {
    let task = Task::PickUpRedCube;
    let seeds = 100..120u64;
    let mut ticks = Vec::new();
    for seed in seeds.clone() {
        let (m, s) = run_expert(task, seed, |_| {});
        let i = task.object_index(&s).unwrap();
        let done = m.done_at().unwrap_or_else(|| {
            panic!(
                "seed {seed}: not lifted (best {:.3} m, held {:?})",
                m.best_progress(),
                s.held()
            )
        });
        // Still held and up at the end: the expert holds, it does not drop the cube.
        assert_eq!(s.held(), Some(i), "seed {seed}");
        assert!(m.is_done_now(&s), "seed {seed}");
        ticks.push(done);
    }
    let mean = ticks.iter().sum::<u64>() as f64 / ticks.len() as f64;
    let worst = *ticks.iter().max().unwrap();
    eprintln!(
        "pick: {}/{} seeds, mean {mean:.1} ticks to success, worst {worst}",
        ticks.len(),
        seeds.count()
    );
    // Slack left for a learned policy, which is slower than the expert.
    assert!(worst + 30 <= task.episode_steps(), "worst {worst} ticks");
}

#[test]
fn the_cube_is_not_picked_without_closing_on_it() {
    let task = Task::PickUpRedCube;
    for seed in 100..106u64 {
        for (what, command) in [("open", -1.0f32), ("closed", 1.0)] {
            let (m, s) = run_expert(task, seed, |a| a[6] = command);
            let i = task.object_index(&s).unwrap();
            assert!(
                m.done_at().is_none(),
                "seed {seed}: gripper kept {what} counted"
            );
            assert_eq!(
                s.held(),
                None,
                "seed {seed}: gripper kept {what} held something"
            );
            let z = s.objects()[i].pose.translation.z;
            assert!(
                (z - s.objects()[i].shape.rest_height()).abs() < 1e-9,
                "seed {seed}: the cube left the table ({z}) with the gripper {what}"
            );
        }
        // An arm that stays home does nothing.
        let mut s = sim(seed);
        let mut m = TaskMonitor::new(task, &s).unwrap();
        for _ in 0..task.episode_steps() {
            s.hold();
            assert!(!m.update(&s));
        }
    }
}

#[test]
fn the_pick_counts_only_a_held_cube_lifted_5_cm() {
    let task = Task::PickUpRedCube;
    let mut s = sim(9);
    let i = task.object_index(&s).unwrap();
    // The cube square to the fingers (home: they close along base y), below the TCP.
    let tcp = s.tcp_pose().translation.vector;
    s.place_object(i, tcp.x, tcp.y, 0.0).unwrap();
    let mut m = TaskMonitor::new(task, &s).unwrap();
    put_tcp(&mut s, [tcp.x, tcp.y, 0.015]);
    assert!(!m.update(&s), "open fingers round the cube counted");
    for _ in 0..20 {
        s.apply_action(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
            .unwrap();
    }
    assert_eq!(s.held(), Some(i), "closing did not grasp the cube");
    assert!(s.objects()[i].grasped);
    put_tcp(&mut s, [tcp.x, tcp.y, 0.015 + 0.02]);
    assert!(!m.update(&s), "a 2 cm lift counted");
    assert!((m.progress(&s) - 0.02).abs() < 1e-3, "{}", m.progress(&s));
    put_tcp(&mut s, [tcp.x, tcp.y, 0.015 + LIFT_HEIGHT - 0.002]);
    assert!(!m.update(&s), "just under the height counted");
    put_tcp(&mut s, [tcp.x, tcp.y, 0.015 + LIFT_HEIGHT + 0.002]);
    assert!(m.update(&s), "a held cube lifted far enough did not count");
    assert!(m.best_progress() > LIFT_HEIGHT);
    // Opening drops it: no longer done now (success stays latched for the episode).
    s.apply_action(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
        .unwrap();
    assert_eq!(s.held(), None);
    assert!(!m.is_done_now(&s) && m.update(&s));
}

#[test]
fn the_staged_value_ranks_the_approach_before_contact() {
    // Pick: closer to the grasp point is better while the cube is not held; any held scene
    // ranks above every unheld one, and a higher lift above a lower one.
    let task = Task::PickUpRedCube;
    let mut s = sim(9);
    let i = task.object_index(&s).unwrap();
    let tcp = s.tcp_pose().translation.vector;
    s.place_object(i, tcp.x, tcp.y, 0.0).unwrap();
    let m = TaskMonitor::new(task, &s).unwrap();
    put_tcp(&mut s, [tcp.x, tcp.y, 0.12]);
    let far = m.staged_value(&s);
    put_tcp(&mut s, [tcp.x, tcp.y, 0.05]);
    let near = m.staged_value(&s);
    put_tcp(&mut s, [tcp.x, tcp.y, GRASP_HEIGHT]);
    let there = m.staged_value(&s);
    assert!(far < near && near < there, "{far} {near} {there}");
    assert!(there.abs() < 1e-3, "at the grasp point: {there}");
    assert_eq!(
        m.progress(&s),
        0.0,
        "progress alone cannot tell these apart"
    );
    for _ in 0..20 {
        s.apply_action(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
            .unwrap();
    }
    assert_eq!(s.held(), Some(i));
    let held = m.staged_value(&s);
    assert!(held >= HELD_BONUS - 1e-3 && held > there, "{held}");
    put_tcp(&mut s, [tcp.x, tcp.y, GRASP_HEIGHT + 0.03]);
    assert!(m.staged_value(&s) > held + 0.02);

    // Push: nearer the block's push side is better before it moves, and moving it toward
    // +y is better still; reaches are minus the distance, as their progress.
    let task = Task::PushBlueBlockLeft;
    let mut s = sim(5);
    let i = task.object_index(&s).unwrap();
    let m = TaskMonitor::new(task, &s).unwrap();
    let b = s.objects()[i].pose.translation.vector;
    put_tcp(&mut s, [b.x, b.y - 0.15, 0.12]);
    let far = m.staged_value(&s);
    put_tcp(&mut s, [b.x, b.y - 0.08, PUSH_HEIGHT + 0.01]);
    let near = m.staged_value(&s);
    assert!(far < near, "{far} {near}");
    s.place_object(i, b.x, b.y + 0.03, 0.0).unwrap();
    put_tcp(&mut s, [b.x, b.y - 0.05, PUSH_HEIGHT + 0.01]);
    let moved = m.staged_value(&s);
    assert!(moved > near, "{near} {moved}");
    for task in [Task::ReachRedCube, Task::ReachGreenBall] {
        let s = sim(3);
        let m = TaskMonitor::new(task, &s).unwrap();
        assert_eq!(m.staged_value(&s), -m.progress(&s));
    }
}
