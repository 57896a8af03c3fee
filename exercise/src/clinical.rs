//! Patient-reported outcomes: pain on the 0-10 numeric rating scale and the QuickDASH
//! disability score. Types that parse, not validate: a [`PainScore`] or a
//! [`QuickDash`] that exists is valid.

use serde::{Deserialize, Serialize};

/// Pain on the numeric rating scale, 0 (no pain) to 10 (worst pain imaginable).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "u8", into = "u8")]
pub struct PainScore(u8);

/// A value that is not a valid score.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ScoreError {
    /// Pain outside 0..=10.
    #[error("pain must be a whole number from 0 (no pain) to 10 (worst pain), not {0}")]
    Pain(i64),
    /// Wrong number of QuickDASH items.
    #[error("QuickDASH has {expected} items, got {got}")]
    ItemCount {
        /// 11.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// An answer outside 1..=5.
    #[error("QuickDASH item {item} must be 1 to 5 (or left unanswered), not {value}")]
    Item {
        /// 1-based item number.
        item: usize,
        /// The answer.
        value: i64,
    },
    /// Too few answers to score.
    #[error("QuickDASH needs at least {min} of the {items} items answered to be scored, got {got}")]
    TooFewAnswers {
        /// 10.
        min: usize,
        /// 11.
        items: usize,
        /// Answered.
        got: usize,
    },
}

impl PainScore {
    /// The score, if `v` is 0..=10.
    pub fn new(v: i64) -> Result<PainScore, ScoreError> {
        u8::try_from(v)
            .ok()
            .filter(|v| *v <= 10)
            .map(PainScore)
            .ok_or(ScoreError::Pain(v))
    }

    /// The number.
    pub fn value(self) -> u8 {
        self.0
    }
}

impl TryFrom<u8> for PainScore {
    type Error = ScoreError;
    fn try_from(v: u8) -> Result<Self, Self::Error> {
        PainScore::new(i64::from(v))
    }
}

impl From<PainScore> for u8 {
    fn from(p: PainScore) -> u8 {
        p.0
    }
}

/// Items of the QuickDASH questionnaire.
pub const QUICKDASH_ITEMS: usize = 11;
/// Fewest answered items that can be scored (QuickDASH manual: no more than one missing).
pub const QUICKDASH_MIN_ANSWERED: usize = 10;
/// How often the patient is offered the questionnaire, days.
pub const QUICKDASH_INTERVAL_DAYS: i64 = 28;

/// A scored QuickDASH: the 11 answers (1 = no difficulty ... 5 = unable; `None` =
/// unanswered) and the score 0 (no disability) to 100.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QuickDash {
    answers: [Option<u8>; QUICKDASH_ITEMS],
    score: f64,
}

impl QuickDash {
    /// Scores answers per the QuickDASH manual (Institute for Work & Health): at least 10
    /// of 11 items answered, score = (sum of the answers / number answered - 1) x 25.
    pub fn score(answers: &[Option<i64>]) -> Result<QuickDash, ScoreError> {
        if answers.len() != QUICKDASH_ITEMS {
            return Err(ScoreError::ItemCount {
                expected: QUICKDASH_ITEMS,
                got: answers.len(),
            });
        }
        let mut out = [None; QUICKDASH_ITEMS];
        for (k, a) in answers.iter().enumerate() {
            if let Some(v) = *a {
                if !(1..=5).contains(&v) {
                    return Err(ScoreError::Item {
                        item: k + 1,
                        value: v,
                    });
                }
                out[k] = Some(v as u8);
            }
        }
        let given: Vec<f64> = out.iter().flatten().map(|v| f64::from(*v)).collect();
        if given.len() < QUICKDASH_MIN_ANSWERED {
            return Err(ScoreError::TooFewAnswers {
                min: QUICKDASH_MIN_ANSWERED,
                items: QUICKDASH_ITEMS,
                got: given.len(),
            });
        }
        let mean = given.iter().sum::<f64>() / given.len() as f64;
        Ok(QuickDash {
            answers: out,
            score: (mean - 1.0) * 25.0,
        })
    }

    /// The score, 0..=100.
    pub fn value(&self) -> f64 {
        self.score
    }

    /// The answers.
    pub fn answers(&self) -> &[Option<u8>; QUICKDASH_ITEMS] {
        &self.answers
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pain_parses_0_to_10_only() {
        assert_eq!(PainScore::new(0).map(PainScore::value), Ok(0));
        assert_eq!(PainScore::new(10).map(PainScore::value), Ok(10));
        assert_eq!(PainScore::new(11), Err(ScoreError::Pain(11)));
        assert_eq!(PainScore::new(-1), Err(ScoreError::Pain(-1)));
        assert!(serde_json::from_str::<PainScore>("11").is_err());
        assert_eq!(serde_json::from_str::<PainScore>("4").unwrap().value(), 4);
    }

    #[test]
    fn quickdash_scores_by_its_manual() {
        // All 1: no disability, 0. All 5: 100.
        assert_eq!(QuickDash::score(&[Some(1); 11]).unwrap().value(), 0.0);
        assert_eq!(QuickDash::score(&[Some(5); 11]).unwrap().value(), 100.0);
        // Hand-computed: answers 3,3,2,4,1,2,3,5,2,3 and one missing: sum 28 over 10,
        // (2.8 - 1) x 25 = 45.
        let a = [
            Some(3),
            Some(3),
            Some(2),
            Some(4),
            Some(1),
            Some(2),
            Some(3),
            Some(5),
            Some(2),
            Some(3),
            None,
        ];
        assert!((QuickDash::score(&a).unwrap().value() - 45.0).abs() < 1e-12);
        // Two missing: not scored.
        let mut b = a;
        b[0] = None;
        assert!(matches!(
            QuickDash::score(&b),
            Err(ScoreError::TooFewAnswers { got: 9, .. })
        ));
        assert!(matches!(
            QuickDash::score(&[Some(6); 11]),
            Err(ScoreError::Item { item: 1, value: 6 })
        ));
        assert!(QuickDash::score(&[Some(1); 10]).is_err());
    }
}
