//! `--resume`: a partial output (finished after Ctrl-C, or cut short by a crash) is copied into the
//! new output frame by frame; a frame counts as done when its diagnostics message is there (the last
//! of its messages), so a frame cut in half is dropped and run again, and a done one is never run
//! twice. Frames are known by the left picture's log time, which all their messages carry.

use std::collections::HashSet;

use super::output::DepthLog;

/// What a previous run left: the frames it finished, and whether its file was cut short.
pub struct Previous {
    pub done: HashSet<u64>,
    pub refused: u64,
    pub dropped_messages: usize,
    pub cut_short: Option<String>,
}

/// Copies the finished frames of `messages` (a previous output) into `out`.
pub fn carry_over(
    messages: impl Iterator<Item = Result<mcap::Message<'static>, impl std::fmt::Display>>,
    diagnostics_topic: &str,
    out: &mut DepthLog,
) -> anyhow::Result<Previous> {
    let mut prev = Previous {
        done: HashSet::new(),
        refused: 0,
        dropped_messages: 0,
        cut_short: None,
    };
    let mut frame: Vec<mcap::Message<'static>> = Vec::new();
    for m in messages {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                prev.cut_short = Some(e.to_string());
                break;
            }
        };
        if frame.first().is_some_and(|f| f.log_time != m.log_time) {
            // a frame without its diagnostics, followed by another: it was not finished
            prev.dropped_messages += frame.len();
            frame.clear();
        }
        let (last, log_time) = (m.channel.topic == diagnostics_topic, m.log_time);
        if last && is_error(&m.data) {
            prev.refused += 1;
        }
        frame.push(m);
        if last {
            for f in frame.drain(..) {
                out.copy(&f)?;
            }
            prev.done.insert(log_time);
        }
    }
    prev.dropped_messages += frame.len();
    Ok(prev)
}

/// A DiagnosticArray whose first status has level ERROR.
fn is_error(data: &[u8]) -> bool {
    let mut r = match super::cdr::CdrReader::new(data) {
        Ok(r) => r,
        Err(_) => return false,
    };
    let level = (|| {
        r.i32("sec")?;
        r.u32("nanosec")?;
        r.string("frame_id")?;
        r.u32("status")?;
        r.u8("level")
    })();
    level.is_ok_and(|l| l == 2)
}
