//! Errors from configuring or stepping the simulated arm.

/// Why the simulated arm refused a request. A refused request leaves the sim unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// The configuration names no camera view.
    #[error("the sim needs at least one camera view (known views: {known})", known = crate::sim::KNOWN_VIEWS.join(", "))]
    NoViews,
    /// A view name the sim cannot render.
    #[error("unknown camera view {name:?}; the sim renders {known}", known = crate::sim::KNOWN_VIEWS.join(", "))]
    UnknownView {
        /// The name as given.
        name: String,
    },
    /// The same view is listed twice.
    #[error("camera view {name:?} is listed twice; list each view once")]
    DuplicateView {
        /// The repeated name.
        name: String,
    },
    /// The image size is zero or too large.
    #[error("image size {height}x{width} is not supported: height and width must be 1..={max}")]
    ImageSize {
        /// Requested height.
        height: usize,
        /// Requested width.
        width: usize,
        /// Largest side accepted.
        max: usize,
    },
    /// A configuration value is out of range.
    #[error("sim config {field} = {value}: {expected}")]
    Config {
        /// The field.
        field: &'static str,
        /// The value given, as text.
        value: String,
        /// What would be accepted.
        expected: &'static str,
    },
    /// An action vector of the wrong length.
    #[error("action has {got} values, expected {expected} (delta xyz, delta axis-angle, gripper)")]
    ActionLength {
        /// Length given.
        got: usize,
        /// Length required.
        expected: usize,
    },
    /// A NaN or infinite number in an input.
    #[error("{what} has a non-finite value at index {index}; nothing was applied")]
    NonFinite {
        /// Which input (e.g. `action`).
        what: &'static str,
        /// First offending element.
        index: usize,
    },
    /// Joint positions outside the arm's limits.
    #[error("joint {joint} = {value} rad is outside its limits [{lower}, {upper}]")]
    JointLimit {
        /// Joint index, 0-based.
        joint: usize,
        /// The value given.
        value: f64,
        /// Lower limit.
        lower: f64,
        /// Upper limit.
        upper: f64,
    },
    /// A caller buffer of the wrong size.
    #[error("{what} buffer holds {got} elements, expected {expected}")]
    BufferSize {
        /// Which buffer.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length required.
        expected: usize,
    },
    /// A snapshot from a sim with a different scene.
    #[error("snapshot has {got} objects, this sim has {expected}; restore snapshots only into a sim built with the same config")]
    Snapshot {
        /// Objects in the snapshot.
        got: usize,
        /// Objects in this sim.
        expected: usize,
    },
    /// An object index past the scene's objects.
    #[error("object index {index} is out of range; the scene has {count} objects")]
    ObjectIndex {
        /// The index given.
        index: usize,
        /// How many objects there are.
        count: usize,
    },
}
