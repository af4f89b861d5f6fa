//! Progress of a long log: one line redrawn in place on a terminal (frames, frames/s, ETA when the
//! input's summary says how many frames to expect), a plain line every `every` otherwise.

use std::io::Write;
use std::time::{Duration, Instant};

pub struct Progress {
    started: Instant,
    last: Option<Instant>,
    terminal: bool,
    every: Duration,
    expected: Option<u64>,
}

impl Progress {
    pub fn new(terminal: bool, expected: Option<u64>, every: Duration) -> Self {
        Progress {
            started: Instant::now(),
            last: None,
            terminal,
            every,
            expected,
        }
    }

    /// Shows `done` frames (`refused` of them refused) if it is time to.
    pub fn tick(&mut self, done: u64, refused: u64) {
        let now = Instant::now();
        let due = if self.terminal {
            Duration::from_millis(200)
        } else {
            self.every
        };
        if self.last.is_some_and(|t| now - t < due) {
            return;
        }
        self.last = Some(now);
        let line = status_line(done, refused, self.expected, now - self.started);
        let mut err = std::io::stderr().lock();
        if self.terminal {
            let _ = write!(err, "\r\x1b[2K{line}");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }

    /// Ends the redrawn line.
    pub fn done(&mut self, done: u64, refused: u64) {
        let line = status_line(done, refused, self.expected, self.started.elapsed());
        if self.terminal {
            eprintln!("\r\x1b[2K{line}");
        } else {
            eprintln!("{line}");
        }
    }
}

/// `120/500 frames (24%), 5.1 frames/s, ETA 1m14s, 2 refused`.
pub fn status_line(done: u64, refused: u64, expected: Option<u64>, elapsed: Duration) -> String {
    let s = elapsed.as_secs_f64();
    let rate = if s > 0.0 { done as f64 / s } else { 0.0 };
    let mut line = match expected {
        Some(n) if n > 0 => format!("{done}/{n} frames ({:.0}%)", 100.0 * done as f64 / n as f64),
        _ => format!("{done} frames"),
    };
    line.push_str(&format!(", {rate:.2} frames/s"));
    if let Some(n) = expected.filter(|&n| n > done && rate > 0.0) {
        let eta = ((n - done) as f64 / rate).round() as u64;
        line.push_str(&format!(", ETA {}", clock(eta)));
    }
    if refused > 0 {
        line.push_str(&format!(", {refused} refused"));
    }
    line
}

fn clock(s: u64) -> String {
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_has_rate_and_eta() {
        let l = status_line(120, 2, Some(500), Duration::from_secs(60));
        assert_eq!(
            l,
            "120/500 frames (24%), 2.00 frames/s, ETA 3m10s, 2 refused"
        );
        assert_eq!(
            status_line(10, 0, None, Duration::from_secs(5)),
            "10 frames, 2.00 frames/s"
        );
        assert_eq!(clock(7300), "2h01m");
    }
}
