//! The sequence numbers stored of a session, as ranges (the writer's duplicate cache).

/// A set of sequence numbers as sorted, disjoint, non-adjacent inclusive ranges: a session
/// streamed without loss is one range whatever its length.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub(super) struct SeqRanges(Vec<(u64, u64)>);

impl SeqRanges {
    /// Index of the first range whose end is >= `seq`.
    pub(super) fn find(&self, seq: u64) -> usize {
        self.0.partition_point(|&(_, last)| last < seq)
    }

    pub(super) fn contains(&self, seq: u64) -> bool {
        self.0.get(self.find(seq)).is_some_and(|&(f, _)| f <= seq)
    }

    /// Adds `first..=last` (may overlap or touch existing ranges).
    pub(super) fn insert_range(&mut self, first: u64, last: u64) {
        // Fast path: appending right after (or beyond) the last range.
        if let Some(end) = self.0.last_mut() {
            if end.1.checked_add(1) == Some(first) {
                end.1 = last.max(end.1);
                return;
            }
            if end.1 < first {
                self.0.push((first, last));
                return;
            }
        } else {
            self.0.push((first, last));
            return;
        }
        // General case: merge every range that overlaps or touches [first, last].
        let lo = self
            .0
            .partition_point(|&(_, l)| l.saturating_add(1) < first);
        let hi = self
            .0
            .partition_point(|&(f, _)| f <= last.saturating_add(1));
        let (mut f, mut l) = (first, last);
        for &(a, b) in &self.0[lo..hi] {
            f = f.min(a);
            l = l.max(b);
        }
        self.0.splice(lo..hi, [(f, l)]);
    }

    pub(super) fn insert(&mut self, seq: u64) {
        self.insert_range(seq, seq);
    }

    /// The numbers of `0..=last_seq` not in the set, lowest first, at most `limit`.
    pub(super) fn missing(&self, last_seq: u64, limit: usize) -> Vec<u64> {
        let mut out = Vec::new();
        let mut next: u64 = 0;
        for &(f, l) in &self.0 {
            while next < f && next <= last_seq {
                if out.len() == limit {
                    return out;
                }
                out.push(next);
                next += 1;
            }
            if next > last_seq {
                return out;
            }
            next = next.max(l.saturating_add(1));
        }
        while next <= last_seq && out.len() < limit {
            out.push(next);
            next += 1;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ranges(v: &[(u64, u64)]) -> SeqRanges {
        SeqRanges(v.to_vec())
    }

    #[test]
    fn seq_ranges_merge_inserts_in_any_order() {
        let mut r = SeqRanges::default();
        for s in [0, 1, 2, 5, 7, 6, 3] {
            r.insert(s);
        }
        assert_eq!(r, ranges(&[(0, 3), (5, 7)]));
        r.insert(4);
        assert_eq!(r, ranges(&[(0, 7)]));
        r.insert(7);
        assert_eq!(r, ranges(&[(0, 7)]));
        r.insert_range(20, 30);
        r.insert_range(10, 12);
        r.insert_range(11, 21);
        assert_eq!(r, ranges(&[(0, 7), (10, 30)]));
        r.insert_range(8, 9);
        assert_eq!(r, ranges(&[(0, 30)]));
        r.insert(u64::MAX);
        assert_eq!(r, ranges(&[(0, 30), (u64::MAX, u64::MAX)]));
    }

    #[test]
    fn seq_ranges_contains_and_missing() {
        let r = ranges(&[(0, 3), (5, 7), (10, 10)]);
        let inside: Vec<u64> = (0..12).filter(|&s| r.contains(s)).collect();
        assert_eq!(inside, vec![0, 1, 2, 3, 5, 6, 7, 10]);
        assert_eq!(r.missing(11, 100), vec![4, 8, 9, 11]);
        assert_eq!(r.missing(11, 2), vec![4, 8]);
        assert_eq!(r.missing(7, 100), vec![4]);
        assert_eq!(r.missing(3, 100), Vec::<u64>::new());
        assert_eq!(SeqRanges::default().missing(2, 100), vec![0, 1, 2]);
        assert_eq!(ranges(&[(2, 4)]).missing(6, 100), vec![0, 1, 5, 6]);
    }
}
