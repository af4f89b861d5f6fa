//! `--resume`: a partial output (finished after Ctrl-C, or cut short by a crash) is copied into the
//! new output frame by frame; a frame counts as done when its diagnostics message is there (the last
//! of its messages), so a frame cut in half is dropped and run again, and a done one is never run
//! twice. Frames are known by the left picture's log time, which all their messages carry. Several
//! earlier files (a finished output and a crashed run's partial one) are carried in turn, a frame
//! that one of them already gave skipped in the next.

use std::collections::HashSet;

use super::output::DepthLog;

/// What earlier runs left: the frames they finished, and whether a file was cut short.
#[derive(Default)]
pub struct Previous {
    pub done: HashSet<u64>,
    pub refused: u64,
    pub dropped_messages: usize,
    pub cut_short: bool,
}

/// Copies the finished frames of `messages` (an earlier output) that `prev` does not have yet
/// into `out`, and adds them to `prev`.
pub fn carry_over(
    messages: impl Iterator<Item = Result<mcap::Message<'static>, impl std::fmt::Display>>,
    diagnostics_topic: &str,
    out: &mut DepthLog,
    prev: &mut Previous,
) -> anyhow::Result<()> {
    let mut frame: Vec<mcap::Message<'static>> = Vec::new();
    for m in messages {
        let m = match m {
            Ok(m) => m,
            Err(_) => {
                prev.cut_short = true;
                break;
            }
        };
        if frame.first().is_some_and(|f| f.log_time != m.log_time) {
            // a frame without its diagnostics, followed by another: it was not finished
            prev.dropped_messages += frame.len();
            frame.clear();
        }
        let (last, log_time) = (m.channel.topic == diagnostics_topic, m.log_time);
        frame.push(m);
        if last {
            if prev.done.insert(log_time) {
                if frame.last().is_some_and(|d| is_error(&d.data)) {
                    prev.refused += 1;
                }
                for f in frame.drain(..) {
                    out.copy(&f)?;
                }
            }
            frame.clear();
        }
    }
    prev.dropped_messages += frame.len();
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::super::input::LogMessages;
    use super::super::output::{self, FrameContext};
    use super::super::ros::Header;
    use super::*;
    use bi3d_api::proto as pb;

    /// An output of `frames` answered frames at log times 1.. (each a mask and its diagnostics).
    fn output(path: &std::path::Path, frames: u64) {
        let mut out = DepthLog::create(path).unwrap();
        let header = Header::default();
        for t in 1..=frames {
            let ctx = FrameContext {
                prefix: "/bi3d",
                header: &header,
                camera_info: None,
                calibration: None,
                sequence: t,
            };
            let d = pb::EstimateResponse {
                mode: pb::Mode::Binary as i32,
                labels: Some(pb::Array {
                    shape: vec![1, 1],
                    dtype: pb::ElementType::Uint8 as i32,
                    data: vec![1],
                }),
                ..Default::default()
            };
            let messages = if t == 2 {
                output::refused_messages(
                    &ctx,
                    &pb::FrameError {
                        code: "corrupt_image".into(),
                        message: "cut".into(),
                    },
                )
            } else {
                output::answer_messages(&ctx, &d)
            };
            for m in &messages {
                out.write(m, t).unwrap();
            }
        }
        out.finish().unwrap();
    }

    #[test]
    fn finished_frames_are_carried_once_from_several_files() {
        let dir = std::env::temp_dir().join(format!("bi3d-log-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (whole, cut, merged) = (
            dir.join("whole.mcap"),
            dir.join("cut.mcap"),
            dir.join("merged.mcap"),
        );
        output(&whole, 3);
        // the same three frames, the file cut inside its one chunk (the summary after it is most
        // of a file this small): the longest cut that leaves fewer than three frames readable
        output(&cut, 3);
        let bytes = std::fs::read(&cut).unwrap();
        let readable = |n: usize| {
            std::fs::write(&cut, &bytes[..n]).unwrap();
            LogMessages::new(vec![cut.clone()])
                .map_while(Result::ok)
                .filter(|m| m.channel.topic == "/bi3d/diagnostics")
                .count()
        };
        let at = (16..bytes.len())
            .rev()
            .step_by(8)
            .find(|&n| readable(n) < 3)
            .unwrap();
        readable(at);

        let mut prev = Previous::default();
        let mut out = DepthLog::create(&merged).unwrap();
        carry_over(
            LogMessages::new(vec![cut.clone()]),
            "/bi3d/diagnostics",
            &mut out,
            &mut prev,
        )
        .unwrap();
        assert!(prev.cut_short);
        let from_cut = prev.done.len();
        assert!(from_cut < 3, "the cut file cannot hold all three frames");
        carry_over(
            LogMessages::new(vec![whole]),
            "/bi3d/diagnostics",
            &mut out,
            &mut prev,
        )
        .unwrap();
        out.finish().unwrap();
        assert_eq!(prev.done, HashSet::from([1, 2, 3]));
        assert_eq!(prev.refused, 1);
        // every frame once: 3 diagnostics, 2 masks (frame 2 was refused)
        let topics: Vec<String> = LogMessages::new(vec![merged])
            .map(|m| m.unwrap().channel.topic.clone())
            .collect();
        assert_eq!(
            topics.iter().filter(|t| *t == "/bi3d/diagnostics").count(),
            3
        );
        assert_eq!(topics.iter().filter(|t| *t == "/bi3d/mask").count(), 2);
        let _ = std::fs::remove_dir_all(dir);
    }
}
