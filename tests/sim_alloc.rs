//! The sim's per-tick paths (apply_action, hold, render, keypoints_into, state, snapshot,
//! restore) must not
//! allocate: checked with a counting allocator. The count is per thread, so other tests
//! running in parallel do not show up.

use mowam::sim::{SimArm, SimConfig, ViewKeypoints};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::allocations;

#[test]
fn ticks_renders_and_keypoints_do_not_allocate() {
    let mut sim = SimArm::new(SimConfig::default()).unwrap();
    let mut images = vec![0u8; sim.image_len()];
    let mut keypoints = vec![ViewKeypoints::INVALID; 2];
    let mut render_side = sim.clone();
    // The grasp path included: the cube under the TCP, descend, close, lift, open, push.
    sim.place_object(0, 0.307, 0.0, 0.0).unwrap();
    let schedule = |t: usize| match t {
        0..23 => [0.0, 0.0, -0.02, 0.0, 0.0, 0.0, -1.0],
        23..40 => [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        40..50 => [0.0, 0.01, 0.01, 0.0, 0.0, 0.01, 1.0],
        50..55 => [0.0, 0.0, -0.01, 0.0, 0.0, 0.0, -1.0],
        _ => [0.01, -0.01, 0.0, 0.02, 0.0, 0.0, 1.0],
    };
    let before = allocations();
    let mut checksum = 0.0f32;
    let mut held = false;
    for t in 0..100 {
        held |= sim.apply_action(&schedule(t)).unwrap().held.is_some();
        sim.hold();
        sim.render(&mut images).unwrap();
        // Handing the pose to a render thread: a Copy snapshot, restored in place.
        render_side.restore(&sim.snapshot()).unwrap();
        render_side.render(&mut images).unwrap();
        sim.keypoints_into(&mut keypoints).unwrap();
        checksum +=
            sim.state()[0] + keypoints[0].left[0] + sim.objects()[0].pose.translation.x as f32;
        // Refused input takes the error path without allocating either.
        assert!(sim.apply_action(&[f32::NAN; 7]).is_err());
    }
    assert_eq!(allocations() - before, 0);
    assert!(checksum.is_finite());
    assert!(held, "the schedule should have grasped the cube");
    // reset reuses the scene's storage too.
    let before = allocations();
    sim.reset(42);
    assert_eq!(allocations() - before, 0);
}
