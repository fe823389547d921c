//! The safety layer between the policy and the robot: nothing reaches the arm around it.
//!
//! Actions are end-effector deltas `[dx, dy, dz, drx, dry, drz, gripper, ...]` in raw units.
//! Per step the translation and rotation are clipped to configured norms, the resulting target
//! is kept inside a workspace box, the gripper command to its range; any NaN or infinity
//! rejects the whole action, and the arm holds. Beside the per-action checks a
//! [`TrackingMonitor`] compares where the arm is with where it was sent: an arm that stays
//! far from its commanded position (a collision, a controller that stopped following) fails
//! the run closed, holding.

use serde::Deserialize;

/// Limits of one robot. The `[safety]` table of the robot config.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Largest end-effector translation per control step, metres.
    pub max_step_translation: f32,
    /// Largest end-effector rotation per control step, radians.
    pub max_step_rotation: f32,
    /// Workspace box, lower corner (base frame, metres).
    pub workspace_min: [f32; 3],
    /// Workspace box, upper corner.
    pub workspace_max: [f32; 3],
    /// Gripper command range.
    pub gripper_min: f32,
    /// See `gripper_min`.
    pub gripper_max: f32,
    /// Largest distance (m) between the measured end-effector position and the last
    /// commanded target that is tolerated for `tracking_ticks` ticks in a row.
    pub max_tracking_error: f32,
    /// Consecutive control ticks over `max_tracking_error` before the arm is held and the
    /// run stops with a robot fault.
    pub tracking_ticks: u32,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            max_step_translation: 0.02,
            max_step_rotation: 0.1,
            // Around the simulated arm's table (base frame; the table top is z = 0).
            workspace_min: [0.15, -0.5, 0.01],
            workspace_max: [0.85, 0.5, 0.8],
            gripper_min: -1.0,
            gripper_max: 1.0,
            // Five full-speed steps of lag are normal; half a second ten centimetres off is not.
            max_tracking_error: 0.1,
            tracking_ticks: 10,
        }
    }
}

impl SafetyConfig {
    /// Checks the limits make sense; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        let finite = |v: f32| v.is_finite();
        if !(finite(self.max_step_translation) && self.max_step_translation > 0.0) {
            return Err(format!(
                "safety.max_step_translation is {}, must be > 0",
                self.max_step_translation
            ));
        }
        if !(finite(self.max_step_rotation) && self.max_step_rotation > 0.0) {
            return Err(format!(
                "safety.max_step_rotation is {}, must be > 0",
                self.max_step_rotation
            ));
        }
        for i in 0..3 {
            if !(finite(self.workspace_min[i])
                && finite(self.workspace_max[i])
                && self.workspace_min[i] < self.workspace_max[i])
            {
                return Err(format!(
                    "safety.workspace_min[{i}] = {} must be below workspace_max[{i}] = {}",
                    self.workspace_min[i], self.workspace_max[i]
                ));
            }
        }
        if !(finite(self.gripper_min)
            && finite(self.gripper_max)
            && self.gripper_min <= self.gripper_max)
        {
            return Err(format!(
                "safety.gripper_min {} must not exceed gripper_max {}",
                self.gripper_min, self.gripper_max
            ));
        }
        if !(finite(self.max_tracking_error) && self.max_tracking_error > 0.0) {
            return Err(format!(
                "safety.max_tracking_error is {}, must be > 0 (metres)",
                self.max_tracking_error
            ));
        }
        if self.tracking_ticks == 0 {
            return Err("safety.tracking_ticks is 0, must be at least 1".into());
        }
        Ok(())
    }
}

/// Watches that the arm follows its commands. Allocation-free (control thread).
///
/// The commanded position integrates the translations that were sent, from the measured
/// position at the first one; it leaks back toward the measured position with a time constant
/// of [`TRACKING_TIME_CONSTANT`], so small, benign tracking errors (an arm that undershoots
/// each step a little) cannot add up over a long run, while an arm that does not move at all
/// falls behind by about its commanded speed times that constant.
#[derive(Debug, Clone)]
pub struct TrackingMonitor {
    max_error: f32,
    ticks: u32,
    leak: f32,
    workspace: ([f32; 3], [f32; 3]),
    over: u32,
    worst: f32,
    largest: f32,
    target: Option<[f32; 3]>,
}

/// How fast the commanded position forgets old tracking errors (seconds).
pub const TRACKING_TIME_CONSTANT: f32 = 1.0;

/// The arm did not follow: it stayed farther than the limit for the configured ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingFault {
    /// Distance (m) at the last of those ticks.
    pub error_m: f32,
    /// Largest distance seen in the run of ticks over the limit.
    pub worst_m: f32,
    /// The limit.
    pub limit_m: f32,
    /// Ticks in a row over the limit.
    pub ticks: u32,
}

impl TrackingMonitor {
    /// A monitor with the limits of `config` for a loop of `period`; nothing is checked
    /// before the first command.
    pub fn new(config: &SafetyConfig, period: std::time::Duration) -> Self {
        Self {
            max_error: config.max_tracking_error,
            ticks: config.tracking_ticks.max(1),
            leak: (period.as_secs_f32() / TRACKING_TIME_CONSTANT).clamp(0.0, 1.0),
            workspace: (config.workspace_min, config.workspace_max),
            over: 0,
            worst: 0.0,
            largest: 0.0,
            target: None,
        }
    }

    /// Compares the measured end-effector position (base frame) with the commanded one; a
    /// fault once it has been over the limit for the configured ticks in a row.
    pub fn check(&mut self, measured: [f32; 3]) -> Result<(), TrackingFault> {
        let Some(target) = self.target.as_mut() else {
            return Ok(());
        };
        let error = (0..3)
            .map(|i| (measured[i] - target[i]).powi(2))
            .sum::<f32>()
            .sqrt();
        if measured.iter().all(|v| v.is_finite()) {
            for (t, m) in target.iter_mut().zip(measured) {
                *t += self.leak * (m - *t);
            }
        }
        self.largest = self.largest.max(error);
        // NaN counts as over the limit: a position we cannot trust is not tracking.
        if error <= self.max_error {
            self.over = 0;
            self.worst = 0.0;
            return Ok(());
        }
        self.over += 1;
        self.worst = if error.is_nan() {
            error
        } else {
            self.worst.max(error)
        };
        if self.over >= self.ticks {
            return Err(TrackingFault {
                error_m: error,
                worst_m: self.worst,
                limit_m: self.max_error,
                ticks: self.over,
            });
        }
        Ok(())
    }

    /// Records an action that was sent from `ee_position`: its translation moves the target.
    pub fn commanded(&mut self, ee_position: [f32; 3], delta: &[f32]) {
        if delta.len() >= 3 {
            let from = self.target.unwrap_or(ee_position);
            // The arm is never expected outside the workspace box, whatever was integrated.
            let (lo, hi) = self.workspace;
            self.target = Some(std::array::from_fn(|i| {
                (from[i] + delta[i]).clamp(lo[i], hi[i])
            }));
        }
    }

    /// Stops comparing until the next command (commands are not reaching the arm); the
    /// commanded position restarts from the measured one then.
    pub fn pause(&mut self) {
        self.target = None;
        self.over = 0;
        self.worst = 0.0;
    }

    /// The largest distance between measured and commanded position so far (m).
    pub fn largest_error(&self) -> f32 {
        self.largest
    }
}

/// Counts of each [`SafetyEvent`] kind over a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SafetyCounts([u64; SafetyEvent::ALL.len()]);

impl SafetyCounts {
    /// Counts every event in `events`.
    pub fn add(&mut self, events: SafetyEvents) {
        for e in events.iter() {
            self.0[e.index()] += 1;
        }
    }
    /// How often `e` happened.
    pub fn get(&self, e: SafetyEvent) -> u64 {
        self.0[e.index()]
    }
    /// (event, count) for every kind, in declaration order.
    pub fn iter(&self) -> impl Iterator<Item = (SafetyEvent, u64)> + '_ {
        SafetyEvent::ALL.iter().map(|&e| (e, self.get(e)))
    }
}

/// What the safety layer did to an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafetyEvent {
    /// Translation or rotation per step was clipped.
    DeltaClipped,
    /// The target would leave the workspace box; the translation was clipped to it.
    WorkspaceClipped,
    /// The gripper command was outside its range.
    GripperClipped,
    /// The action held NaN or infinity; the arm holds instead.
    NonFinite,
    /// The action had the wrong length; the arm holds instead.
    WrongLength,
}

impl SafetyEvent {
    /// Every kind, in declaration order: the one table counters and reports use.
    pub const ALL: [SafetyEvent; 5] = [
        SafetyEvent::DeltaClipped,
        SafetyEvent::WorkspaceClipped,
        SafetyEvent::GripperClipped,
        SafetyEvent::NonFinite,
        SafetyEvent::WrongLength,
    ];

    /// Position in [`SafetyEvent::ALL`].
    fn index(self) -> usize {
        match self {
            SafetyEvent::DeltaClipped => 0,
            SafetyEvent::WorkspaceClipped => 1,
            SafetyEvent::GripperClipped => 2,
            SafetyEvent::NonFinite => 3,
            SafetyEvent::WrongLength => 4,
        }
    }

    /// Words for reports.
    pub fn name(self) -> &'static str {
        match self {
            SafetyEvent::DeltaClipped => "delta clipped",
            SafetyEvent::WorkspaceClipped => "workspace clipped",
            SafetyEvent::GripperClipped => "gripper clipped",
            SafetyEvent::NonFinite => "non-finite",
            SafetyEvent::WrongLength => "wrong length",
        }
    }
}

/// At most one event of each kind per action.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SafetyEvents(u8);

impl SafetyEvents {
    fn add(&mut self, e: SafetyEvent) {
        self.0 |= 1 << e.index();
    }
    /// Whether `e` happened.
    pub fn contains(self, e: SafetyEvent) -> bool {
        self.0 & (1 << e.index()) != 0
    }
    /// Whether nothing happened.
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
    /// The events, in declaration order.
    pub fn iter(self) -> impl Iterator<Item = SafetyEvent> {
        SafetyEvent::ALL
            .into_iter()
            .filter(move |e| self.contains(*e))
    }
}

/// The verdict on one action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Send the (possibly clipped) action.
    Send,
    /// Do not send it; hold instead.
    Hold,
}

/// Applies the limits in place. `ee_position` is the current end-effector position.
///
/// Allocation-free: it runs on the control thread every tick.
pub fn check(
    config: &SafetyConfig,
    action: &mut [f32],
    ee_position: [f32; 3],
) -> (Verdict, SafetyEvents) {
    let mut events = SafetyEvents::default();
    if action.len() < 7 {
        events.add(SafetyEvent::WrongLength);
        return (Verdict::Hold, events);
    }
    if action.iter().any(|v| !v.is_finite()) || ee_position.iter().any(|v| !v.is_finite()) {
        events.add(SafetyEvent::NonFinite);
        return (Verdict::Hold, events);
    }
    if clip_norm(&mut action[0..3], config.max_step_translation)
        | clip_norm(&mut action[3..6], config.max_step_rotation)
    {
        events.add(SafetyEvent::DeltaClipped);
    }
    for i in 0..3 {
        let target = ee_position[i] + action[i];
        let clamped = target.clamp(config.workspace_min[i], config.workspace_max[i]);
        if clamped != target {
            action[i] = clamped - ee_position[i];
            events.add(SafetyEvent::WorkspaceClipped);
        }
    }
    let g = action[6].clamp(config.gripper_min, config.gripper_max);
    if g != action[6] {
        action[6] = g;
        events.add(SafetyEvent::GripperClipped);
    }
    (Verdict::Send, events)
}

fn clip_norm(v: &mut [f32], max: f32) -> bool {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > max {
        let s = max / norm;
        v.iter_mut().for_each(|x| *x *= s);
        true
    } else {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EE: [f32; 3] = [0.5, 0.0, 0.4];

    #[test]
    fn small_actions_pass_unchanged() {
        let mut a = [0.005, -0.005, 0.0, 0.01, 0.0, 0.0, 0.5];
        let before = a;
        let (v, e) = check(&SafetyConfig::default(), &mut a, EE);
        assert_eq!((v, e.is_empty(), a), (Verdict::Send, true, before));
    }

    #[test]
    fn large_deltas_are_clipped_to_the_step_norm_keeping_direction() {
        let mut a = [0.3, 0.4, 0.0, 0.0, 0.0, 1.0, 0.0];
        let (v, e) = check(&SafetyConfig::default(), &mut a, EE);
        assert_eq!(v, Verdict::Send);
        assert!(e.contains(SafetyEvent::DeltaClipped));
        assert!(
            (a[0] - 0.012).abs() < 1e-6 && (a[1] - 0.016).abs() < 1e-6,
            "{a:?}"
        );
        assert!((a[5] - 0.1).abs() < 1e-6);
    }

    #[test]
    fn the_workspace_box_and_gripper_range_hold() {
        let cfg = SafetyConfig::default();
        let mut a = [0.01, 0.0, -0.015, 0.0, 0.0, 0.0, 3.0];
        let (v, e) = check(&cfg, &mut a, [0.845, 0.0, 0.02]);
        assert_eq!(v, Verdict::Send);
        assert!(
            e.contains(SafetyEvent::WorkspaceClipped) && e.contains(SafetyEvent::GripperClipped)
        );
        assert!(
            (0.845 + a[0] - 0.85).abs() < 1e-6 && (0.02 + a[2] - 0.01).abs() < 1e-6,
            "{a:?}"
        );
        assert_eq!(a[6], 1.0);
    }

    #[test]
    fn nan_or_inf_anywhere_holds() {
        for i in 0..7 {
            let mut a = [0.0; 7];
            a[i] = if i % 2 == 0 { f32::NAN } else { f32::INFINITY };
            let (v, e) = check(&SafetyConfig::default(), &mut a, EE);
            assert_eq!(v, Verdict::Hold);
            assert_eq!(e.iter().collect::<Vec<_>>(), vec![SafetyEvent::NonFinite]);
        }
        let (v, _) = check(&SafetyConfig::default(), &mut [0.0; 3], EE);
        assert_eq!(v, Verdict::Hold);
    }

    #[test]
    fn an_arm_that_stays_off_its_target_faults_after_n_ticks() {
        let cfg = SafetyConfig {
            max_tracking_error: 0.05,
            tracking_ticks: 3,
            ..Default::default()
        };
        let mut t = TrackingMonitor::new(&cfg, std::time::Duration::ZERO);
        // Nothing commanded yet: nothing to compare with.
        assert!(t.check([9.0, 9.0, 9.0]).is_ok());
        t.commanded(EE, &[0.01, 0.0, 0.0]);
        assert!(t.check([0.51, 0.0, 0.4]).is_ok());
        // Two ticks far off, then back: the count restarts.
        assert!(t.check([0.7, 0.0, 0.4]).is_ok());
        assert!(t.check([0.7, 0.0, 0.4]).is_ok());
        assert!(t.check([0.52, 0.0, 0.4]).is_ok());
        assert!(t.check([0.7, 0.0, 0.4]).is_ok());
        assert!(t.check([0.8, 0.0, 0.4]).is_ok());
        let f = t.check([0.75, 0.0, 0.4]).unwrap_err();
        assert_eq!(f.ticks, 3);
        assert!(
            (f.error_m - 0.24).abs() < 1e-5 && (f.worst_m - 0.29).abs() < 1e-5,
            "{f:?}"
        );
        // An arm that never moves falls behind the translations it was sent.
        let period = std::time::Duration::from_millis(50);
        let mut t = TrackingMonitor::new(&cfg, period);
        let faulted = (0..40).find(|_| {
            let f = t.check(EE).is_err();
            t.commanded(EE, &[0.01, 0.0, 0.0]);
            f
        });
        assert!(faulted.is_some_and(|n| n > 3), "{faulted:?}");
        // An arm that follows a little short every step never does: the error leaks away.
        let mut t = TrackingMonitor::new(&cfg, period);
        let mut at = EE;
        for i in 0..4000 {
            let dir = if (i / 20) % 2 == 0 { 1.0 } else { -1.0 };
            t.check(at).unwrap();
            t.commanded(at, &[0.01 * dir, 0.0, 0.0]);
            at[0] += 0.009 * dir;
        }
        assert!(t.largest_error() < 0.03, "{}", t.largest_error());
        // A position that is not a number is not tracking either.
        let mut t = TrackingMonitor::new(&cfg, std::time::Duration::ZERO);
        t.commanded(EE, &[0.0; 7]);
        for _ in 0..2 {
            assert!(t.check([f32::NAN; 3]).is_ok());
        }
        assert!(t.check([f32::NAN; 3]).is_err());
    }

    #[test]
    fn counts_follow_the_one_table() {
        let mut c = SafetyCounts::default();
        let mut a = [f32::NAN; 7];
        let (_, e) = check(&SafetyConfig::default(), &mut a, EE);
        c.add(e);
        assert_eq!(c.get(SafetyEvent::NonFinite), 1);
        assert_eq!(c.iter().map(|(_, n)| n).sum::<u64>(), 1);
    }

    #[test]
    fn invalid_limits_are_named() {
        let cfg = SafetyConfig {
            workspace_min: [1.0, 0.0, 0.0],
            workspace_max: [0.5, 1.0, 1.0],
            ..Default::default()
        };
        assert!(cfg.validate().unwrap_err().contains("workspace_min[0]"));
    }
}
