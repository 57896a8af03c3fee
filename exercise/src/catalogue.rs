//! The exercise catalogue: what each exercise is called (English and Spanish), how the
//! patient does it, which joint angles it measures and in which direction, where it
//! starts, and its default end-range goal.
//!
//! One definition for the agent (what to announce, which joint to count), the server
//! (which joint a set's range of motion and repetitions are taken on, what a goal means)
//! and the web app (names, instructions; served as JSON by `GET /api/v1/exercises`).
//!
//! Default goals are the thesis' normal amplitudes (BRIEF.md, "Movements measured"):
//! one-directional movements give the angle reached (shoulder flexion 90 deg), two-sided
//! ones the total arc of one repetition (pronation + supination 170 deg). A physician
//! sets each patient's own goal in the plan; these are only the starting values.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use telearm_body::Joint;

/// A language the patient-facing texts exist in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Language {
    /// English.
    #[default]
    En,
    /// Spanish (telearm's first patients speak Spanish).
    Es,
}

impl Language {
    /// Both, English first.
    pub const ALL: [Language; 2] = [Language::En, Language::Es];

    /// The ISO 639-1 code used in JSON and URLs.
    pub fn code(self) -> &'static str {
        match self {
            Language::En => "en",
            Language::Es => "es",
        }
    }
}

impl FromStr for Language {
    type Err = UnknownExercise;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Language::ALL
            .into_iter()
            .find(|l| l.code() == s)
            .ok_or_else(|| UnknownExercise {
                value: s.to_owned(),
                expected: "en, es".into(),
            })
    }
}

/// A text in every [`Language`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Text {
    /// English.
    pub en: &'static str,
    /// Spanish.
    pub es: &'static str,
}

impl Text {
    /// The text in `lang`.
    pub fn get(&self, lang: Language) -> &'static str {
        match lang {
            Language::En => self.en,
            Language::Es => self.es,
        }
    }
}

/// In which direction of a signed joint angle (BRIEF.md signs) an exercise moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// Towards positive angles (flexion, abduction, ...): the amplitude of a repetition
    /// is its peak angle.
    Positive,
    /// Towards negative angles (shoulder extension): the amplitude is minus its trough.
    Negative,
    /// Both ways around a starting posture (pronation and supination): the amplitude is
    /// the total arc, peak minus trough.
    Both,
}

/// One joint angle an exercise measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Measure {
    /// The joint angle.
    pub joint: Joint,
    /// The direction that counts.
    pub direction: Direction,
}

/// Where each repetition starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartPosition {
    /// The calibration pose: standing or sitting upright, arm hanging at the side,
    /// elbow straight, palm facing the thigh.
    ArmAtSide,
    /// Upper arm at the side, elbow bent to 90 deg, thumb up.
    ElbowBent,
    /// Upper arm at the side, elbow bent to 90 deg, palm down.
    ElbowBentPalmDown,
}

impl StartPosition {
    /// The starting position in words.
    pub fn text(self) -> Text {
        match self {
            StartPosition::ArmAtSide => Text {
                en: "Sit or stand upright, arm hanging at your side, elbow straight, palm facing your thigh.",
                es: "Siéntese o párese derecho, con el brazo colgando al costado, el codo estirado y la palma hacia el muslo.",
            },
            StartPosition::ElbowBent => Text {
                en: "Keep your upper arm at your side and bend the elbow to a right angle, thumb up.",
                es: "Mantenga el brazo pegado al cuerpo y doble el codo en ángulo recto, con el pulgar hacia arriba.",
            },
            StartPosition::ElbowBentPalmDown => Text {
                en: "Keep your upper arm at your side, bend the elbow to a right angle and turn the palm down.",
                es: "Mantenga el brazo pegado al cuerpo, doble el codo en ángulo recto y gire la palma hacia abajo.",
            },
        }
    }
}

/// Whether an exercise trains one joint or a task of daily life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// One movement of the thesis' table of movements.
    SingleJoint,
    /// A task of daily life (several joints move; the first measure is counted).
    Functional,
}

/// An exercise id: the name stored in plans, sets, the wire and URLs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExerciseId {
    /// Arm forward and up.
    ShoulderFlexion,
    /// Arm backward.
    ShoulderExtension,
    /// Arm sideways and up.
    ShoulderAbduction,
    /// Elbow at 90: forearm towards the belly and out.
    ShoulderRotation,
    /// Bend and straighten the elbow.
    ElbowFlexion,
    /// Elbow at 90: palm down and palm up.
    ForearmPronation,
    /// Elbow at 90: hand bent towards the palm and back.
    WristFlexion,
    /// Elbow at 90, palm down: hand towards the little finger and the thumb.
    WristDeviation,
    /// Bring the hand to the mouth (drinking from a cup) and back.
    HandToMouth,
    /// Reach forward to a shelf at shoulder height and back.
    ReachForward,
}

/// A string that is not an exercise id (or language code).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown exercise {value:?}; expected one of: {expected}")]
pub struct UnknownExercise {
    /// The rejected input.
    pub value: String,
    /// The accepted names, comma separated.
    pub expected: String,
}

impl ExerciseId {
    /// Every exercise, in catalogue order.
    pub const ALL: [ExerciseId; 10] = [
        ExerciseId::ShoulderFlexion,
        ExerciseId::ShoulderExtension,
        ExerciseId::ShoulderAbduction,
        ExerciseId::ShoulderRotation,
        ExerciseId::ElbowFlexion,
        ExerciseId::ForearmPronation,
        ExerciseId::WristFlexion,
        ExerciseId::WristDeviation,
        ExerciseId::HandToMouth,
        ExerciseId::ReachForward,
    ];

    /// The snake_case id.
    pub fn name(self) -> &'static str {
        self.exercise().id_name
    }

    /// The exercise named `name` ([`ExerciseId::name`]).
    pub fn from_name(name: &str) -> Option<ExerciseId> {
        ExerciseId::ALL.into_iter().find(|e| e.name() == name)
    }

    /// Its catalogue entry.
    pub fn exercise(self) -> &'static Exercise {
        &CATALOGUE[self as usize]
    }
}

impl fmt::Display for ExerciseId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ExerciseId {
    type Err = UnknownExercise;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ExerciseId::from_name(s).ok_or_else(|| UnknownExercise {
            value: s.to_owned(),
            expected: ExerciseId::ALL.map(ExerciseId::name).join(", "),
        })
    }
}

/// One catalogue entry.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Exercise {
    /// Id.
    pub id: ExerciseId,
    #[serde(skip)]
    id_name: &'static str,
    /// Single joint or functional task.
    pub kind: Kind,
    /// Name shown to patients and physicians.
    pub name: Text,
    /// What to do, in one or two sentences.
    pub instructions: Text,
    /// Where each repetition starts.
    pub start_position: StartPosition,
    /// The joint angles measured; the first one's repetitions are counted and its
    /// amplitude is compared with the goal.
    pub measures: &'static [Measure],
    /// Default end-range goal (amplitude in the primary measure's direction), degrees.
    pub default_goal_deg: f64,
    /// Default tolerance of the goal, degrees.
    pub default_tolerance_deg: f64,
}

impl Exercise {
    /// The counted measure.
    pub fn primary(&self) -> Measure {
        self.measures[0]
    }
}

const fn m(joint: Joint, direction: Direction) -> Measure {
    Measure { joint, direction }
}

use Direction::{Both, Negative, Positive};

/// The catalogue, in [`ExerciseId::ALL`] order.
pub static CATALOGUE: [Exercise; 10] = [
    Exercise {
        id: ExerciseId::ShoulderFlexion,
        id_name: "shoulder_flexion",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Shoulder flexion",
            es: "Flexión de hombro",
        },
        instructions: Text {
            en: "Raise your straight arm forward and up as far as is comfortable, then lower it slowly.",
            es: "Levante el brazo estirado hacia adelante y arriba hasta donde le sea cómodo, y bájelo despacio.",
        },
        start_position: StartPosition::ArmAtSide,
        measures: &[m(Joint::ShoulderFlexion, Positive)],
        default_goal_deg: 90.0,
        default_tolerance_deg: 5.0,
    },
    Exercise {
        id: ExerciseId::ShoulderExtension,
        id_name: "shoulder_extension",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Shoulder extension",
            es: "Extensión de hombro",
        },
        instructions: Text {
            en: "Move your straight arm backward as far as is comfortable, without leaning forward, then bring it back.",
            es: "Lleve el brazo estirado hacia atrás hasta donde le sea cómodo, sin inclinarse hacia adelante, y regréselo.",
        },
        start_position: StartPosition::ArmAtSide,
        measures: &[m(Joint::ShoulderFlexion, Negative)],
        default_goal_deg: 45.0,
        default_tolerance_deg: 5.0,
    },
    Exercise {
        id: ExerciseId::ShoulderAbduction,
        id_name: "shoulder_abduction",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Shoulder abduction",
            es: "Abducción de hombro",
        },
        instructions: Text {
            en: "Raise your straight arm out to the side and up, palm down, then lower it slowly.",
            es: "Levante el brazo estirado hacia el costado y arriba, con la palma hacia abajo, y bájelo despacio.",
        },
        start_position: StartPosition::ArmAtSide,
        measures: &[m(Joint::ShoulderAbduction, Positive)],
        default_goal_deg: 90.0,
        default_tolerance_deg: 5.0,
    },
    Exercise {
        id: ExerciseId::ShoulderRotation,
        id_name: "shoulder_rotation",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Shoulder rotation",
            es: "Rotación de hombro",
        },
        instructions: Text {
            en: "Keep the elbow at your side: swing the forearm in towards your belly, then out to the side.",
            es: "Mantenga el codo pegado al cuerpo: lleve el antebrazo hacia el abdomen y luego hacia afuera.",
        },
        start_position: StartPosition::ElbowBent,
        measures: &[m(Joint::ShoulderRotation, Both)],
        default_goal_deg: 180.0,
        default_tolerance_deg: 10.0,
    },
    Exercise {
        id: ExerciseId::ElbowFlexion,
        id_name: "elbow_flexion",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Elbow flexion",
            es: "Flexión de codo",
        },
        instructions: Text {
            en: "Bend your elbow to bring the hand towards your shoulder, then straighten the arm fully.",
            es: "Doble el codo para llevar la mano hacia el hombro y luego estire el brazo por completo.",
        },
        start_position: StartPosition::ArmAtSide,
        measures: &[m(Joint::ElbowFlexion, Positive)],
        default_goal_deg: 140.0,
        default_tolerance_deg: 5.0,
    },
    Exercise {
        id: ExerciseId::ForearmPronation,
        id_name: "forearm_pronation",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Forearm pronation and supination",
            es: "Pronación y supinación del antebrazo",
        },
        instructions: Text {
            en: "With the elbow bent, turn the palm down, then turn it up, keeping the elbow still.",
            es: "Con el codo doblado, gire la palma hacia abajo y luego hacia arriba, sin mover el codo.",
        },
        start_position: StartPosition::ElbowBent,
        measures: &[m(Joint::ForearmPronation, Both)],
        default_goal_deg: 170.0,
        default_tolerance_deg: 10.0,
    },
    Exercise {
        id: ExerciseId::WristFlexion,
        id_name: "wrist_flexion",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Wrist flexion and extension",
            es: "Flexión y extensión de muñeca",
        },
        instructions: Text {
            en: "With the elbow bent, bend the hand towards the palm, then back the other way.",
            es: "Con el codo doblado, doble la mano hacia la palma y luego hacia el otro lado.",
        },
        start_position: StartPosition::ElbowBent,
        measures: &[m(Joint::WristFlexion, Both)],
        default_goal_deg: 105.0,
        default_tolerance_deg: 5.0,
    },
    Exercise {
        id: ExerciseId::WristDeviation,
        id_name: "wrist_deviation",
        kind: Kind::SingleJoint,
        name: Text {
            en: "Wrist deviation",
            es: "Desviación de muñeca",
        },
        instructions: Text {
            en: "With the palm down, move the hand towards the little finger, then towards the thumb.",
            es: "Con la palma hacia abajo, mueva la mano hacia el dedo meñique y luego hacia el pulgar.",
        },
        start_position: StartPosition::ElbowBentPalmDown,
        measures: &[m(Joint::WristDeviation, Both)],
        default_goal_deg: 45.0,
        default_tolerance_deg: 5.0,
    },
    Exercise {
        id: ExerciseId::HandToMouth,
        id_name: "hand_to_mouth",
        kind: Kind::Functional,
        name: Text {
            en: "Hand to mouth",
            es: "Mano a la boca",
        },
        instructions: Text {
            en: "Pick up a light cup from the table, bring it to your mouth as if to drink, and put it back.",
            es: "Tome un vaso ligero de la mesa, llévelo a la boca como para beber y vuelva a dejarlo.",
        },
        start_position: StartPosition::ArmAtSide,
        measures: &[
            m(Joint::ElbowFlexion, Positive),
            m(Joint::ShoulderFlexion, Positive),
        ],
        default_goal_deg: 130.0,
        default_tolerance_deg: 10.0,
    },
    Exercise {
        id: ExerciseId::ReachForward,
        id_name: "reach_forward",
        kind: Kind::Functional,
        name: Text {
            en: "Reach forward",
            es: "Alcanzar hacia adelante",
        },
        instructions: Text {
            en: "Reach forward to a shelf at shoulder height as if to take something, then bring the hand back.",
            es: "Estire el brazo hacia un estante a la altura del hombro como para tomar algo, y regrese la mano.",
        },
        start_position: StartPosition::ArmAtSide,
        measures: &[
            m(Joint::ShoulderFlexion, Positive),
            m(Joint::ElbowFlexion, Positive),
        ],
        default_goal_deg: 80.0,
        default_tolerance_deg: 10.0,
    },
];

/// The catalogue entry of an exercise named in older data: the ids above, and the names
/// the simulator and earlier agents used for the functional tasks (`drink`, `reach`).
pub fn from_legacy_name(name: &str) -> Option<ExerciseId> {
    match name {
        "drink" => Some(ExerciseId::HandToMouth),
        "reach" => Some(ExerciseId::ReachForward),
        other => ExerciseId::from_name(other),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_is_in_id_order_and_names_round_trip() {
        for (k, id) in ExerciseId::ALL.into_iter().enumerate() {
            assert_eq!(CATALOGUE[k].id, id);
            assert_eq!(id.exercise().id, id);
            assert_eq!(ExerciseId::from_name(id.name()), Some(id));
            assert_eq!(id.name().parse::<ExerciseId>(), Ok(id));
            // serde's snake_case spelling is the same name.
            assert_eq!(
                serde_json::to_value(id).unwrap(),
                serde_json::json!(id.name())
            );
        }
        assert!("shoulder".parse::<ExerciseId>().is_err());
        assert_eq!(from_legacy_name("drink"), Some(ExerciseId::HandToMouth));
        assert_eq!(from_legacy_name("free"), None);
    }

    #[test]
    fn every_thesis_movement_and_two_functional_tasks() {
        // Thesis table 4: each joint angle of the seven, with both shoulder flexion and
        // extension.
        let single: Vec<_> = CATALOGUE
            .iter()
            .filter(|e| e.kind == Kind::SingleJoint)
            .collect();
        assert_eq!(single.len(), 8);
        for joint in Joint::ALL {
            assert!(single.iter().any(|e| e.primary().joint == joint), "{joint}");
        }
        assert_eq!(
            CATALOGUE
                .iter()
                .filter(|e| e.kind == Kind::Functional)
                .count(),
            2
        );
        // Thesis amplitudes as default goals.
        assert_eq!(
            ExerciseId::ShoulderRotation.exercise().default_goal_deg,
            180.0
        );
        assert_eq!(ExerciseId::ElbowFlexion.exercise().default_goal_deg, 140.0);
        assert_eq!(
            ExerciseId::ShoulderExtension.exercise().default_goal_deg,
            45.0
        );
    }

    #[test]
    fn texts_exist_in_both_languages() {
        for e in &CATALOGUE {
            for t in [e.name, e.instructions, e.start_position.text()] {
                for lang in Language::ALL {
                    assert!(!t.get(lang).trim().is_empty(), "{:?} {lang:?}", e.id);
                }
                assert_ne!(t.en, t.es, "{:?} not translated", e.id);
            }
        }
        assert_eq!("es".parse::<Language>(), Ok(Language::Es));
    }
}
