//! The body conventions every part of telearm shares (BRIEF.md, "Conventions every part
//! shares"; docs/joint-angles.md): the four segments that carry a sensor, the arm, and the
//! seven clinical joint angles, with their names, their order and their signs.
//!
//! One definition for the simulator, the motion math, the agent, the wire messages and the
//! server. The names are the ones in CSV headers, JSON, URLs and the web app; the order is
//! the order of every array of joints or segments (CSV columns, `Sample::angles_deg`, the
//! board's sensor index).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A string that is not one of the names of [`Joint`], [`Side`] or [`Segment`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} {value:?}; expected one of: {expected}")]
pub struct UnknownName {
    /// What was being parsed ("joint", "side", "segment").
    pub kind: &'static str,
    /// The rejected input.
    pub value: String,
    /// The accepted names, comma separated.
    pub expected: String,
}

/// Number of joint angles per sample.
pub const JOINT_COUNT: usize = 7;

/// The seven clinical joint angles (BRIEF.md, "Joint angles, names and signs"). Values are
/// degrees, zero in the calibration pose, with the same sign for the same movement of
/// either arm (the left arm is mirrored).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Joint {
    /// + flexion (arm forward and up), - extension.
    ShoulderFlexion,
    /// + abduction (arm sideways and up), - adduction.
    ShoulderAbduction,
    /// + internal rotation, - external rotation.
    ShoulderRotation,
    /// + flexion (0 = straight), - hyperextension.
    ElbowFlexion,
    /// + pronation, - supination.
    ForearmPronation,
    /// + flexion (palm side), - extension.
    WristFlexion,
    /// + ulnar deviation, - radial deviation.
    WristDeviation,
}

impl Joint {
    /// All seven, in array order (the column order of the `angles` CSV).
    pub const ALL: [Joint; JOINT_COUNT] = [
        Joint::ShoulderFlexion,
        Joint::ShoulderAbduction,
        Joint::ShoulderRotation,
        Joint::ElbowFlexion,
        Joint::ForearmPronation,
        Joint::WristFlexion,
        Joint::WristDeviation,
    ];

    /// The snake_case name used in CSV headers, JSON, URLs and the UI.
    pub fn name(self) -> &'static str {
        match self {
            Joint::ShoulderFlexion => "shoulder_flexion",
            Joint::ShoulderAbduction => "shoulder_abduction",
            Joint::ShoulderRotation => "shoulder_rotation",
            Joint::ElbowFlexion => "elbow_flexion",
            Joint::ForearmPronation => "forearm_pronation",
            Joint::WristFlexion => "wrist_flexion",
            Joint::WristDeviation => "wrist_deviation",
        }
    }

    /// Position in [`Joint::ALL`] (and in every array of joint angles).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The joint named `name` (as printed by [`Joint::name`]).
    pub fn from_name(name: &str) -> Option<Joint> {
        Joint::ALL.into_iter().find(|j| j.name() == name)
    }

    /// The two segments whose relative orientation gives this angle (proximal, distal):
    /// the shoulder's three are the upper arm relative to the thorax; elbow flexion and
    /// pronation the forearm relative to the upper arm; the wrist's two the hand relative
    /// to the forearm (docs/joint-angles.md). An angle is only as good as both sensors.
    pub const fn segments(self) -> [Segment; 2] {
        match self {
            Joint::ShoulderFlexion | Joint::ShoulderAbduction | Joint::ShoulderRotation => {
                [Segment::Thorax, Segment::UpperArm]
            }
            Joint::ElbowFlexion | Joint::ForearmPronation => [Segment::UpperArm, Segment::Forearm],
            Joint::WristFlexion | Joint::WristDeviation => [Segment::Forearm, Segment::Hand],
        }
    }

    /// Whether this angle is computed from `segment`'s sensor.
    pub fn uses(self, segment: Segment) -> bool {
        let [a, b] = self.segments();
        a == segment || b == segment
    }
}

impl fmt::Display for Joint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Joint {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Joint::from_name(s).ok_or_else(|| UnknownName {
            kind: "joint",
            value: s.to_owned(),
            expected: Joint::ALL.map(Joint::name).join(", "),
        })
    }
}

/// Which arm carries the sensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// Right arm.
    #[default]
    Right,
    /// Left arm (mirrored through the sagittal plane, so the same movement gives the same
    /// sign as on the right: docs/joint-angles.md, "Left arm").
    Left,
}

impl Side {
    /// Both, right first.
    pub const ALL: [Side; 2] = [Side::Right, Side::Left];

    /// "right" or "left".
    pub fn name(self) -> &'static str {
        match self {
            Side::Right => "right",
            Side::Left => "left",
        }
    }

    /// The side named `name` (as printed by [`Side::name`]).
    pub fn from_name(name: &str) -> Option<Side> {
        Side::ALL.into_iter().find(|s| s.name() == name)
    }

    /// +1 for the right arm, -1 for the left: the sign of the body frame's Z (the
    /// patient's right) as seen from the arm, e.g. of the shoulder's lateral offset.
    pub fn sign(self) -> f64 {
        match self {
            Side::Right => 1.0,
            Side::Left => -1.0,
        }
    }
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Side {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Side::from_name(s).ok_or_else(|| UnknownName {
            kind: "side",
            value: s.to_owned(),
            expected: Side::ALL.map(Side::name).join(", "),
        })
    }
}

/// Number of body segments carrying a sensor.
pub const SEGMENT_COUNT: usize = 4;

/// Body segments carrying one sensor each, proximal to distal: the kinematic chain
/// thorax -> upper arm -> forearm -> hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Segment {
    /// Thorax (the reference of the shoulder).
    Thorax,
    /// Upper arm (humerus).
    UpperArm,
    /// Forearm.
    Forearm,
    /// Hand.
    Hand,
}

impl Segment {
    /// All four, in array order (CSV rows, `Sample::orientations`, the sensor index on
    /// the board).
    pub const ALL: [Segment; SEGMENT_COUNT] = [
        Segment::Thorax,
        Segment::UpperArm,
        Segment::Forearm,
        Segment::Hand,
    ];

    /// The snake_case name (`thorax`, `upper_arm`, `forearm`, `hand`).
    pub fn name(self) -> &'static str {
        match self {
            Segment::Thorax => "thorax",
            Segment::UpperArm => "upper_arm",
            Segment::Forearm => "forearm",
            Segment::Hand => "hand",
        }
    }

    /// Position in [`Segment::ALL`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The segment named `name` (as printed by [`Segment::name`]).
    pub fn from_name(name: &str) -> Option<Segment> {
        Segment::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The angles computed from this segment's sensor ([`Joint::segments`]), in
    /// [`Joint::ALL`] order.
    pub fn joints(self) -> impl Iterator<Item = Joint> {
        Joint::ALL.into_iter().filter(move |j| j.uses(self))
    }
}

impl fmt::Display for Segment {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Segment {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Segment::from_name(s).ok_or_else(|| UnknownName {
            kind: "segment",
            value: s.to_owned(),
            expected: Segment::ALL.map(Segment::name).join(", "),
        })
    }
}

/// What was wrong with the magnetic field at a segment's sensor: computed by
/// telearm-motion's `trust` module, sent by the agent (telearm-wire's `FieldSpan`), stored
/// and reported by the server. One definition for all three.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldKind {
    /// Its norm or dip left the learned reference: the sensor's filter stopped using it and
    /// held the heading on the gyroscope (its uncertainty grows with time).
    Rejected,
    /// Its direction turned with norm and dip unchanged (a steel table): the filter
    /// followed it, and the elbow's and wrist's constraint held the forearm's and hand's
    /// heading instead.
    Bent,
}

impl FieldKind {
    /// Both, in index order.
    pub const ALL: [FieldKind; 2] = [FieldKind::Rejected, FieldKind::Bent];

    /// The snake_case name (`rejected`, `bent`), on the wire and in storage.
    pub fn name(self) -> &'static str {
        match self {
            FieldKind::Rejected => "rejected",
            FieldKind::Bent => "bent",
        }
    }

    /// Position in [`FieldKind::ALL`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The kind named `name` (as printed by [`FieldKind::name`]).
    pub fn from_name(name: &str) -> Option<FieldKind> {
        FieldKind::ALL.into_iter().find(|k| k.name() == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Which sensors each angle needs, written out by hand from BRIEF.md's definitions
    /// (shoulder: humerus relative to thorax; elbow and pronation: forearm relative to
    /// humerus; wrist: hand relative to forearm).
    #[test]
    fn angles_need_the_two_segments_of_their_joint() {
        let names = |s: Segment| s.joints().map(Joint::name).collect::<Vec<_>>();
        assert_eq!(
            names(Segment::Thorax),
            [
                "shoulder_flexion",
                "shoulder_abduction",
                "shoulder_rotation"
            ]
        );
        assert_eq!(
            names(Segment::UpperArm),
            [
                "shoulder_flexion",
                "shoulder_abduction",
                "shoulder_rotation",
                "elbow_flexion",
                "forearm_pronation"
            ]
        );
        assert_eq!(
            names(Segment::Forearm),
            [
                "elbow_flexion",
                "forearm_pronation",
                "wrist_flexion",
                "wrist_deviation"
            ]
        );
        assert_eq!(names(Segment::Hand), ["wrist_flexion", "wrist_deviation"]);
    }

    /// The names and their order are fixed by BRIEF.md (the `angles` CSV header): written
    /// out here by hand, not derived from the code under test.
    #[test]
    fn names_and_order_are_the_briefs() {
        let joints: Vec<&str> = Joint::ALL.iter().map(|j| j.name()).collect();
        assert_eq!(
            joints,
            [
                "shoulder_flexion",
                "shoulder_abduction",
                "shoulder_rotation",
                "elbow_flexion",
                "forearm_pronation",
                "wrist_flexion",
                "wrist_deviation"
            ]
        );
        let segments: Vec<&str> = Segment::ALL.iter().map(|s| s.name()).collect();
        assert_eq!(segments, ["thorax", "upper_arm", "forearm", "hand"]);
        for (i, j) in Joint::ALL.iter().enumerate() {
            assert_eq!(j.index(), i);
        }
        for (i, s) in Segment::ALL.iter().enumerate() {
            assert_eq!(s.index(), i);
        }
    }

    #[test]
    fn parse_print_and_serde_agree() {
        for j in Joint::ALL {
            assert_eq!(j.name().parse::<Joint>(), Ok(j));
            assert_eq!(j.to_string(), j.name());
            assert_eq!(
                serde_json::to_string(&j).unwrap(),
                format!("\"{}\"", j.name())
            );
        }
        for s in Side::ALL {
            assert_eq!(s.name().parse::<Side>(), Ok(s));
            assert_eq!(
                serde_json::to_string(&s).unwrap(),
                format!("\"{}\"", s.name())
            );
        }
        for g in Segment::ALL {
            assert_eq!(g.name().parse::<Segment>(), Ok(g));
            assert_eq!(
                serde_json::to_string(&g).unwrap(),
                format!("\"{}\"", g.name())
            );
        }
        assert_eq!(Side::Right.sign(), 1.0);
        assert_eq!(Side::Left.sign(), -1.0);
    }

    #[test]
    fn unknown_names_say_what_is_accepted() {
        let e = "elbow".parse::<Joint>().unwrap_err();
        assert_eq!(e.kind, "joint");
        assert!(e.to_string().contains("elbow_flexion"), "{e}");
        let e = "Right".parse::<Side>().unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown side \"Right\"; expected one of: right, left"
        );
        assert!("arm".parse::<Segment>().is_err());
        assert!(serde_json::from_str::<Joint>("\"knee\"").is_err());
    }
}
