//! The safety layer between the policy and the robot: nothing reaches the arm around it.
//!
//! Actions are end-effector deltas `[dx, dy, dz, drx, dry, drz, gripper, ...]` in raw units.
//! Per step the translation and rotation are clipped to configured norms, the resulting target
//! is kept inside a workspace box, the gripper command to its range; any NaN or infinity
//! rejects the whole action, and the arm holds.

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
        Ok(())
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

/// At most one event of each kind per action.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SafetyEvents(u8);

impl SafetyEvents {
    fn add(&mut self, e: SafetyEvent) {
        self.0 |= 1 << e as u8;
    }
    /// Whether `e` happened.
    pub fn contains(self, e: SafetyEvent) -> bool {
        self.0 & (1 << e as u8) != 0
    }
    /// Whether nothing happened.
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
    /// The events, in declaration order.
    pub fn iter(self) -> impl Iterator<Item = SafetyEvent> {
        use SafetyEvent::*;
        [
            DeltaClipped,
            WorkspaceClipped,
            GripperClipped,
            NonFinite,
            WrongLength,
        ]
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
    fn invalid_limits_are_named() {
        let cfg = SafetyConfig {
            workspace_min: [1.0, 0.0, 0.0],
            workspace_max: [0.5, 1.0, 1.0],
            ..Default::default()
        };
        assert!(cfg.validate().unwrap_err().contains("workspace_min[0]"));
    }
}
