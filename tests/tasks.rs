//! The tasks' success tests, the scripted expert, and the demonstrations `collect` records.

use mowam::{
    commands::collect::{record_episode, sim_config},
    robot_model::kinematics::{self, IkOptions},
    sim::{motion, SimArm},
    tasks::{reach_point, Task, TaskMonitor, PUSH_DISTANCE, REACH_TOLERANCE},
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
            _ => assert!(dy.abs() < 1e-6, "{task} moved its object by {dy}"),
        }
    }
}
