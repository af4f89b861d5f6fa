//! Pairing the left and right pictures of a log by their header stamps. Each side's stamps are
//! taken to rise (a camera's own clock): the two oldest waiting pictures pair when their stamps are
//! within the tolerance; otherwise the older of them can never pair and is counted unpaired. A side
//! that keeps arriving while the other is silent is bounded too, its oldest counted unpaired.

use std::collections::VecDeque;

/// A left and a right item whose stamps agree within the tolerance.
#[derive(Debug, PartialEq)]
pub struct Pair<T> {
    pub left_ns: i64,
    pub right_ns: i64,
    pub left: T,
    pub right: T,
}

pub struct Pairer<T> {
    left: VecDeque<(i64, T)>,
    right: VecDeque<(i64, T)>,
    tolerance_ns: i64,
    max_waiting: usize,
    pub unpaired_left: u64,
    pub unpaired_right: u64,
}

#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Left,
    Right,
}

impl<T> Pairer<T> {
    /// `max_waiting`: how many pictures of one side wait for the other before the oldest is given up.
    pub fn new(tolerance_ns: i64, max_waiting: usize) -> Self {
        Pairer {
            left: VecDeque::new(),
            right: VecDeque::new(),
            tolerance_ns,
            max_waiting: max_waiting.max(1),
            unpaired_left: 0,
            unpaired_right: 0,
        }
    }

    /// Adds a picture; returns the pairs it completes, oldest first.
    pub fn push(&mut self, side: Side, stamp_ns: i64, item: T) -> Vec<Pair<T>> {
        match side {
            Side::Left => self.left.push_back((stamp_ns, item)),
            Side::Right => self.right.push_back((stamp_ns, item)),
        }
        let mut out = Vec::new();
        while let (Some(&(l, _)), Some(&(r, _))) = (self.left.front(), self.right.front()) {
            if (l - r).abs() <= self.tolerance_ns {
                let (left_ns, left) = self.left.pop_front().expect("front");
                let (right_ns, right) = self.right.pop_front().expect("front");
                out.push(Pair {
                    left_ns,
                    right_ns,
                    left,
                    right,
                });
            } else if l < r {
                self.left.pop_front();
                self.unpaired_left += 1;
            } else {
                self.right.pop_front();
                self.unpaired_right += 1;
            }
        }
        while self.left.len() > self.max_waiting {
            self.left.pop_front();
            self.unpaired_left += 1;
        }
        while self.right.len() > self.max_waiting {
            self.right.pop_front();
            self.unpaired_right += 1;
        }
        out
    }

    /// The end of the log: what still waits is unpaired.
    pub fn finish(&mut self) {
        self.unpaired_left += self.left.len() as u64;
        self.unpaired_right += self.right.len() as u64;
        self.left.clear();
        self.right.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stamps(pairs: &[Pair<&str>]) -> Vec<(&'static str, i64)> {
        pairs
            .iter()
            .map(|p| (if p.left == "l" { "l" } else { "?" }, p.left_ns))
            .collect()
    }

    #[test]
    fn stamps_within_the_tolerance_pair_in_order() {
        let mut p = Pairer::new(2, 8);
        assert!(p.push(Side::Left, 100, "l").is_empty());
        assert!(p.push(Side::Left, 200, "l").is_empty());
        let got = p.push(Side::Right, 101, "r");
        assert_eq!(stamps(&got), vec![("l", 100)]);
        assert_eq!(got[0].right_ns, 101);
        let got = p.push(Side::Right, 199, "r");
        assert_eq!(stamps(&got), vec![("l", 200)]);
        assert_eq!((p.unpaired_left, p.unpaired_right), (0, 0));
    }

    #[test]
    fn a_picture_without_a_partner_is_counted_and_skipped() {
        let mut p = Pairer::new(5, 8);
        p.push(Side::Left, 0, "l");
        p.push(Side::Left, 100, "l"); // its right was lost
        p.push(Side::Left, 200, "l");
        assert_eq!(stamps(&p.push(Side::Right, 0, "r")), vec![("l", 0)]);
        // right 200 arrives: left 100 is older than anything still to come on the right
        assert_eq!(stamps(&p.push(Side::Right, 200, "r")), vec![("l", 200)]);
        assert_eq!(p.unpaired_left, 1);
        // a right without a left, then the end of the log
        p.push(Side::Right, 300, "r");
        p.push(Side::Left, 400, "l");
        assert_eq!(p.unpaired_right, 1);
        p.finish();
        assert_eq!((p.unpaired_left, p.unpaired_right), (2, 1));
    }

    #[test]
    fn a_silent_side_bounds_what_waits() {
        let mut p = Pairer::new(1, 3);
        for t in 0..10 {
            assert!(p.push(Side::Left, t * 100, "l").is_empty());
        }
        assert_eq!(p.unpaired_left, 7);
        assert_eq!(stamps(&p.push(Side::Right, 900, "r")), vec![("l", 900)]);
        assert_eq!(p.unpaired_left, 9);
    }
}
