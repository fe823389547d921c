//! The hot paths allocate nothing: encode, decode, and the controller's handle and tick.
//!
//! The crate is `no_std` without `alloc`, so the embedded build cannot allocate at all;
//! this test checks the same on the host build (where `std` is linked for tests) with a
//! counting global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use firmware_bridge::controller::ControllerConfig;
use firmware_bridge::controller_to_host::Capabilities;
use firmware_bridge::host_to_controller::{Heartbeat, Hello, Setpoint};
use firmware_bridge::limits::{AxisLimit, Watchdog, Workspace};
use firmware_bridge::{
    encode_frame, Controller, ControllerMessage, Decoder, HostMessage, JointState, JointVector,
    Limits, Measured, Target,
};

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to the system allocator, which upholds the
// `GlobalAlloc` contract; the thread-local counters are const-initialised `Cell`s without
// destructors, so touching them never allocates or recurses into the allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.with(|n| n.set(n.get() + 1));
        }
        // SAFETY: same `layout` the caller gave us, under the same contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this `layout` (see `alloc`).
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Allocations made by `f` on this thread.
fn allocations_in(f: impl FnOnce()) -> u64 {
    ALLOCATIONS.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    ALLOCATIONS.with(Cell::get)
}

fn config() -> ControllerConfig {
    let axis = AxisLimit {
        min: -2.0,
        max: 2.0,
        max_velocity: 1.0,
    };
    ControllerConfig {
        joint_count: 7,
        capabilities: Capabilities::JOINT_SETPOINTS,
        tick_period_us: 1000,
        feedback_period_us: 0,
        hard_limits: Limits {
            joints: [axis; 7].into_iter().collect(),
            gripper: axis,
            workspace: Workspace {
                min: [-1.0; 3],
                max: [1.0; 3],
            },
            max_linear_speed: 1.0,
            max_angular_speed: 1.0,
            watchdog: Watchdog {
                hold_after_us: 50_000,
                fault_after_us: 200_000,
            },
        },
    }
}

#[test]
fn hot_paths_do_not_allocate() {
    let mut controller = Controller::new(config()).unwrap();
    let measured = Measured {
        joints: [JointState::default(); 7].into_iter().collect(),
        gripper: 0.0,
        pose: None,
    };
    // Wire bytes prepared outside the counted region.
    let mut wire = Vec::new();
    wire.extend_from_slice(&encode_frame(&HostMessage::Hello(Hello { session: 1 })));
    wire.extend_from_slice(&encode_frame(&HostMessage::Enable));
    for i in 1..=20u32 {
        let q: JointVector = (0..7).map(|j| 0.01 * (i + j) as f32).collect();
        wire.extend_from_slice(&encode_frame(&HostMessage::Setpoint(Setpoint {
            seq: i,
            target_time_us: 5_000 + 10_000 * u64::from(i),
            target: Target::Joint(q),
            gripper: 0.5,
        })));
        wire.extend_from_slice(&encode_frame(&HostMessage::Heartbeat(Heartbeat {
            counter: i,
        })));
    }
    wire.extend_from_slice(&[0x13, 0x37, 0x00]); // some garbage, too
    let mut rx = Decoder::<HostMessage>::new();
    let mut replies = 0usize;
    let mut sent_bytes = 0usize;

    let n = allocations_in(|| {
        let mut now = 0u64;
        let _ = controller.tick(now, &measured);
        for chunk in wire.chunks(17) {
            for frame in rx.feed(chunk) {
                if let Some(reply) = controller.receive(now, frame) {
                    sent_bytes += encode_frame(&reply).len();
                    replies += 1;
                }
            }
            now += 1_000;
            let out = controller.tick(now, &measured);
            for msg in out.messages() {
                let ControllerMessage::State(_) = msg else {
                    continue;
                };
                sent_bytes += encode_frame(&msg).len();
            }
        }
    });
    assert_eq!(n, 0, "the hot paths allocated {n} times");
    assert!(replies >= 2 && sent_bytes > 0, "the workload ran");
}

#[test]
fn state_sizes_fit_a_small_mcu() {
    // Host sizes (usize = 8 bytes); on a 32-bit MCU they are smaller still.
    let controller = std::mem::size_of::<Controller>();
    let decoder = std::mem::size_of::<Decoder<HostMessage>>();
    println!("Controller: {controller} bytes, Decoder: {decoder} bytes");
    assert!(controller <= 4096, "Controller is {controller} bytes");
    assert!(decoder <= 256, "Decoder is {decoder} bytes");
}
