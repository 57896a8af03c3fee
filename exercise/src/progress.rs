//! Progress of one exercise over sessions: first, latest, best, change and a robust
//! trend, from values the caller has already restricted to completed sets of ended
//! sessions (docs/server.md, "Sets, goals and progress").
//!
//! The trend is the Theil-Sen estimator (Sen 1968: the median of the slopes between every
//! pair of sessions at different times), in degrees per week: one bad session moves a
//! least-squares line, it does not move the median of the pairwise slopes (breakdown point
//! 29 %).

use serde::Serialize;

use crate::sets::median;

/// Milliseconds in a week.
pub const WEEK_MS: f64 = 7.0 * 86_400_000.0;

/// Theil-Sen slope of `(x, y)` points (median of pairwise slopes over pairs with distinct
/// x); None with fewer than two distinct x.
pub fn theil_sen_slope(points: &[(f64, f64)]) -> Option<f64> {
    let mut slopes = Vec::new();
    for (i, a) in points.iter().enumerate() {
        for b in &points[i + 1..] {
            let dx = b.0 - a.0;
            if dx.abs() > 1e-12 {
                slopes.push((b.1 - a.1) / dx);
            }
        }
    }
    (!slopes.is_empty()).then(|| median(&slopes))
}

/// One session's value of an exercise (the best of its completed sets' peaks).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionValue {
    /// When the session started, Unix ms.
    pub started_at_ms: i64,
    /// The value, degrees.
    pub value_deg: f64,
}

/// Summary statistics of an exercise's values over time (oldest first).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Trend {
    /// Sessions counted.
    pub sessions: usize,
    /// First counted session's value.
    pub first_deg: Option<f64>,
    /// Latest counted session's value.
    pub latest_deg: Option<f64>,
    /// Largest value.
    pub best_deg: Option<f64>,
    /// latest - first.
    pub change_deg: Option<f64>,
    /// Theil-Sen slope, degrees per week.
    pub trend_deg_per_week: Option<f64>,
}

/// The trend of values sorted by time.
pub fn trend(values: &[SessionValue]) -> Trend {
    let first = values.first().map(|v| v.value_deg);
    let latest = values.last().map(|v| v.value_deg);
    let t0 = values.first().map_or(0, |v| v.started_at_ms);
    let xy: Vec<(f64, f64)> = values
        .iter()
        .map(|v| ((v.started_at_ms - t0) as f64 / WEEK_MS, v.value_deg))
        .collect();
    Trend {
        sessions: values.len(),
        first_deg: first,
        latest_deg: latest,
        best_deg: values.iter().map(|v| v.value_deg).reduce(f64::max),
        change_deg: first.zip(latest).map(|(f, l)| l - f),
        trend_deg_per_week: theil_sen_slope(&xy),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn theil_sen_ignores_one_outlier_and_needs_two_times() {
        // y = 5 x + 10 with one wild point: the median slope stays 5.
        let mut pts: Vec<(f64, f64)> = (0..8)
            .map(|i| (f64::from(i), 10.0 + 5.0 * f64::from(i)))
            .collect();
        pts[3].1 = 200.0;
        assert!((theil_sen_slope(&pts).unwrap() - 5.0).abs() < 1e-12);
        assert_eq!(theil_sen_slope(&[(1.0, 2.0)]), None);
        assert_eq!(theil_sen_slope(&[(1.0, 2.0), (1.0, 3.0)]), None);
        // Hand-computed: slopes of (0,0),(1,2),(2,3) are 2, 1.5, 1 -> median 1.5.
        assert_eq!(
            theil_sen_slope(&[(0.0, 0.0), (1.0, 2.0), (2.0, 3.0)]),
            Some(1.5)
        );
    }

    #[test]
    fn trend_of_weekly_sessions() {
        let week = WEEK_MS as i64;
        let v: Vec<SessionValue> = [50.0, 55.0, 61.0, 64.0]
            .iter()
            .enumerate()
            .map(|(k, &value_deg)| SessionValue {
                started_at_ms: 1_000 + k as i64 * week,
                value_deg,
            })
            .collect();
        let t = trend(&v);
        assert_eq!(t.sessions, 4);
        assert_eq!(
            (t.first_deg, t.latest_deg, t.best_deg),
            (Some(50.0), Some(64.0), Some(64.0))
        );
        assert_eq!(t.change_deg, Some(14.0));
        // Pairwise slopes 5, 5.5, 4.67, 6, 4.5, 3: median (4.67 + 5) / 2 = 4.833.
        assert!((t.trend_deg_per_week.unwrap() - 29.0 / 6.0).abs() < 1e-9);
        let empty = trend(&[]);
        assert_eq!(
            (empty.sessions, empty.latest_deg, empty.trend_deg_per_week),
            (0, None, None)
        );
    }
}
