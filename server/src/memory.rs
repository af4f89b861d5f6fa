//! Host memory: the budget's default (the cgroup's limit or the machine's memory), the process's
//! resident set as the kernel counts it, handing freed memory back to the kernel, and the model of
//! how much a request's work makes the resident set grow at its peak, learned from the requests that
//! ran alone (the warm-up's calibration runs first).
//!
//! Why the resident set and not the tensors: a request's stage tensors are a small part of what it
//! costs. ONNX Runtime's kernels allocate their intermediate tensors while a graph runs (a batch of
//! SegNet planes at 8.8 MP is gigabytes), the depth heads hold confidence and cost volumes of
//! `planes × H × W`, and the allocator keeps what was freed. Only the kernel's count of resident
//! pages sees all of it, so that is what is measured, per padded size, head and plane count.

use std::collections::BTreeMap;
use std::sync::Mutex;

use bi3d_api::response::MemoryEntry;
use serde::{Deserialize, Serialize};

use crate::budget::CostHead;

/// The share of the limit (the cgroup's, else the machine's) the default budget takes: the rest is
/// headroom for what the budget does not count — the kernel's page cache of a pod's cgroup (it counts
/// against a cgroup's limit), the predictions' error (a mean of peaks, scaled across sizes), and
/// other processes on a machine without a limit.
pub const DEFAULT_SHARE: f64 = 0.8;

/// Where the limit the default budget is taken from was read.
#[derive(Debug, Clone, PartialEq)]
pub struct Limit {
    pub bytes: u64,
    /// `cgroup v2 memory.max`, `cgroup v1 memory.limit_in_bytes` or `MemTotal`.
    pub source: &'static str,
}

/// The memory limit this process runs under: the cgroup's (v2 `memory.max`, v1
/// `memory.limit_in_bytes`) when it sets one below the machine's memory, else `MemTotal`.
pub fn detect_limit() -> Option<Limit> {
    let read = |p: &str| std::fs::read_to_string(p).ok();
    let total = read("/proc/meminfo").and_then(|m| parse_meminfo_total(&m));
    let cgroup = read("/sys/fs/cgroup/memory.max")
        .and_then(|v| parse_cgroup_limit(&v))
        .map(|b| (b, "cgroup v2 memory.max"))
        .or_else(|| {
            read("/sys/fs/cgroup/memory/memory.limit_in_bytes")
                .and_then(|v| parse_cgroup_limit(&v))
                .map(|b| (b, "cgroup v1 memory.limit_in_bytes"))
        });
    choose_limit(cgroup, total)
}

/// The cgroup's limit when it is below the machine's memory (an unlimited v1 cgroup reports a
/// number near 2^63), else the machine's memory.
fn choose_limit(cgroup: Option<(u64, &'static str)>, total: Option<u64>) -> Option<Limit> {
    match (cgroup, total) {
        (Some((c, source)), Some(t)) if c < t => Some(Limit { bytes: c, source }),
        (Some((c, source)), None) => Some(Limit { bytes: c, source }),
        (_, Some(t)) => Some(Limit {
            bytes: t,
            source: "MemTotal",
        }),
        (None, None) => None,
    }
}

/// A cgroup limit file's bytes; `max` (v2's unlimited) is none.
fn parse_cgroup_limit(text: &str) -> Option<u64> {
    let t = text.trim();
    if t == "max" {
        return None;
    }
    t.parse().ok()
}

/// `MemTotal` of `/proc/meminfo`, bytes.
fn parse_meminfo_total(text: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib << 10)
}

/// The process's resident set now and its peak (high-water mark) since the last
/// [`reset_peak`], bytes, from `/proc/self/status`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Resident {
    pub now: u64,
    pub peak: u64,
}

pub fn resident() -> Option<Resident> {
    parse_status(&std::fs::read_to_string("/proc/self/status").ok()?)
}

fn parse_status(text: &str) -> Option<Resident> {
    let kib = |key: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(key))?;
        line.split_whitespace().nth(1)?.parse::<u64>().ok()
    };
    Some(Resident {
        now: kib("VmRSS:")? << 10,
        peak: kib("VmHWM:")? << 10,
    })
}

/// Resets the resident set's high-water mark to its current size (`5` into `/proc/self/clear_refs`,
/// Linux 4.0 on), so the next reading's peak is the peak of what ran since. False where the kernel
/// refuses it: the peak is then the process's peak so far, an overestimate.
pub fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Hands the memory the allocator holds free back to the kernel (glibc's `malloc_trim`): freed
/// blocks below its mmap threshold stay in its arenas otherwise, one arena per thread that
/// allocated, and the resident set stays at its last peak after a large request.
pub fn trim() {
    let t = std::time::Instant::now();
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks and releases glibc's free lists; it takes the arena locks itself.
    unsafe {
        libc::malloc_trim(0);
    }
    tracing::debug!(ms = t.elapsed().as_secs_f64() * 1e3, "malloc_trim");
}

/// What glibc's malloc is told at start-up (`--malloc-tuning true`): blocks of 1 MiB and more are
/// mapped on their own (so freed, they go back to the kernel at once) with transparent huge pages
/// (`hugetlb=1`: a 1080p request's gigabyte of tensors faults in 2 MiB pages, not 4 KiB ones), and
/// a heap's free top is trimmed beyond 4 MiB. glibc's defaults raise both thresholds as large blocks
/// are freed, so each thread's heap kept tens of MB after a large request and one of 8 concurrent
/// 1080p requests left 0.4-0.5 GB resident; with these and ONNX Runtime's arena off the resident set
/// comes back to its idle figure and a lone 1080p binary request took 1.2-1.7 s against 1.9-2.6 s
/// (AMD EPYC, 2 cores, one sitting).
pub const MALLOC_TUNABLES: &str =
    "glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=1048576:glibc.malloc.trim_threshold=4194304";

/// Set in the environment of the process [`tune_malloc`] re-executes, so it does not again.
const TUNED_MARK: &str = "BI3D_MALLOC_TUNED";

/// How glibc's malloc runs in this process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MallocTuning {
    /// With [`MALLOC_TUNABLES`] (the process was re-executed with them).
    Tuned,
    /// `GLIBC_TUNABLES` already set malloc's tunables: they are left as they are.
    Operator(String),
    /// As glibc's defaults have it (`--malloc-tuning false`, another C library, or the re-exec failed).
    Default(String),
}

impl MallocTuning {
    /// Whether large blocks go back to the kernel when freed and fault in huge pages.
    pub fn tuned(&self) -> bool {
        matches!(self, MallocTuning::Tuned)
    }
}

impl std::fmt::Display for MallocTuning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MallocTuning::Tuned => write!(f, "GLIBC_TUNABLES={MALLOC_TUNABLES}"),
            MallocTuning::Operator(t) => write!(f, "GLIBC_TUNABLES={t} (as given)"),
            MallocTuning::Default(why) => write!(f, "glibc's defaults ({why})"),
        }
    }
}

/// With `on`, makes this process run with [`MALLOC_TUNABLES`]: glibc reads them only as a program
/// starts, so the server executes itself again with them in its environment (same pid, arguments
/// and descriptors). Call it first in `main`, before any thread exists. Returns only when no re-exec
/// was needed or it failed; an operator's own `GLIBC_TUNABLES` with malloc tunables is kept.
pub fn tune_malloc(on: bool) -> &'static MallocTuning {
    TUNING.get_or_init(|| tuning(on))
}

/// What [`tune_malloc`] found (glibc's defaults where it was not called: tests, tools).
pub fn malloc_tuning() -> &'static MallocTuning {
    TUNING.get_or_init(|| MallocTuning::Default("not set up".into()))
}

static TUNING: std::sync::OnceLock<MallocTuning> = std::sync::OnceLock::new();

fn tuning(on: bool) -> MallocTuning {
    let given = std::env::var("GLIBC_TUNABLES").unwrap_or_default();
    let tunables = match decide(&given, std::env::var_os(TUNED_MARK).is_some(), on) {
        Ok(done) => return done,
        Err(tunables) => tunables,
    };
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => return MallocTuning::Default(format!("cannot find the executable: {e}")),
    };
    use std::os::unix::process::CommandExt;
    let err = std::process::Command::new(exe)
        .args(std::env::args_os().skip(1))
        .env("GLIBC_TUNABLES", tunables)
        .env(TUNED_MARK, "1")
        .exec();
    MallocTuning::Default(format!("re-executing with GLIBC_TUNABLES failed: {err}"))
}

/// What the process's `GLIBC_TUNABLES` (`given`), whether it is the re-executed one (`marked`) and
/// `--malloc-tuning` (`on`) make of it: how malloc runs, or `Err` with the `GLIBC_TUNABLES` to
/// execute the server again with. A re-executed process never executes again, whatever reached it.
fn decide(given: &str, marked: bool, on: bool) -> Result<MallocTuning, String> {
    if marked && given.contains(MALLOC_TUNABLES) {
        return Ok(MallocTuning::Tuned);
    }
    if given.contains("glibc.malloc.") {
        return Ok(MallocTuning::Operator(given.to_string()));
    }
    if marked {
        return Ok(MallocTuning::Default(
            "executed again with GLIBC_TUNABLES, which did not reach it".into(),
        ));
    }
    if !on {
        return Ok(MallocTuning::Default("--malloc-tuning false".into()));
    }
    if !cfg!(all(target_os = "linux", target_env = "gnu")) {
        return Ok(MallocTuning::Default("not glibc".into()));
    }
    Err(if given.is_empty() {
        MALLOC_TUNABLES.to_string()
    } else {
        format!("{given}:{MALLOC_TUNABLES}")
    })
}

/// Whether the kernel gives transparent huge pages to memory that asks for them
/// (`/sys/kernel/mm/transparent_hugepage/enabled` is `[always]` or `[madvise]`).
pub fn huge_pages_on_request() -> bool {
    std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled")
        .is_ok_and(|t| !t.contains("[never]"))
}

/// One padded size's and head's measured peaks, as a calibration cache keeps them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeakPoints {
    pub head: CostHead,
    pub padded: [u32; 2],
    /// `(planes, bytes, measurements)`
    pub planes: Vec<(u32, f64, u64)>,
}

/// Weight of a new measurement in a decreasing peak; a larger peak is taken at once.
const ALPHA: f64 = 0.25;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Key {
    head: CostHead,
    height: u32,
    width: u32,
}

impl Key {
    fn pixels(&self) -> f64 {
        self.height as f64 * self.width as f64
    }
}

#[derive(Debug, Clone, Copy)]
struct Peak {
    bytes: f64,
    count: u64,
}

/// The learned peak growth of the resident set per (head, padded size) and plane count.
///
/// A size's prediction for `n` planes is the least-squares line `fixed + n · per_plane` through
/// its plane counts' peaks; a size measured at one plane count keeps its point and borrows the
/// nearest line's slope scaled by the pixel count (with no line to borrow, its peak grows in
/// proportion to the planes above its point); a size never measured takes the nearest measured
/// size's line scaled by the pixel count (the activations, the confidence and cost volumes all
/// grow with the pixels). Each plane count keeps a peak that
/// rises to a larger measurement at once and comes down by a quarter of the difference per smaller
/// one, so one quiet run does not make a budget overcommit.
#[derive(Debug, Default)]
pub struct PeakModel {
    entries: Mutex<BTreeMap<Key, BTreeMap<u32, Peak>>>,
}

impl PeakModel {
    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<Key, BTreeMap<u32, Peak>>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A measured peak growth of `bytes` for work of `head` with `planes` planes at `padded`.
    pub fn observe(&self, head: CostHead, padded: (u32, u32), planes: usize, bytes: u64) {
        let key = Key {
            head,
            height: padded.0,
            width: padded.1,
        };
        let mut g = self.lock();
        let peaks = g.entry(key).or_default();
        let x = bytes as f64;
        peaks
            .entry(planes as u32)
            .and_modify(|p| {
                p.bytes = x.max(p.bytes + ALPHA * (x - p.bytes));
                p.count += 1;
            })
            .or_insert(Peak { bytes: x, count: 1 });
    }

    /// The predicted peak growth, bytes (None: nothing measured for this head).
    pub fn predict(&self, head: CostHead, padded: (u32, u32), planes: usize) -> Option<u64> {
        let key = Key {
            head,
            height: padded.0,
            width: padded.1,
        };
        let g = self.lock();
        let own = g.get(&key);
        if let Some((f, s)) = own.and_then(fit) {
            return Some((f + s * planes as f64).max(0.0) as u64);
        }
        // the other sizes of this head with a line of its own
        let lines: Vec<(f64, (f64, f64))> = g
            .iter()
            .filter(|(k, _)| k.head == head && **k != key)
            .filter_map(|(k, p)| fit(p).map(|l| (k.pixels(), l)))
            .collect();
        let line_here = across_sizes(&lines).map(|(a, b, c)| {
            let px = key.pixels();
            ((a + b * px).max(0.0), c * px)
        });
        let nearest = lines
            .iter()
            .min_by(|x, y| {
                let d = |px: f64| (px / key.pixels()).ln().abs();
                d(x.0).total_cmp(&d(y.0))
            })
            .map(|&(px, (f, s))| {
                let r = key.pixels() / px;
                (f * r, s * r)
            });
        let one = own.and_then(|p| p.iter().next().map(|(&n, p)| (n, p.bytes)));
        let bytes = match (one, line_here.or(nearest)) {
            // its one plane count, and the slope other sizes give this one
            (Some((n, b)), Some((_, s))) => {
                let fixed = (b - s * n as f64).max(0.0);
                if planes as u32 >= n {
                    fixed + s * planes as f64
                } else {
                    b
                }
            }
            // its one plane count and nothing to borrow: all of it grows with the planes
            (Some((n, b)), None) => b * (planes.max(1) as f64 / n.max(1) as f64).max(1.0),
            (None, Some((f, s))) => f + s * planes as f64,
            (None, None) => return None,
        };
        Some(bytes.max(0.0) as u64)
    }

    /// Every measured peak, for a calibration cache.
    pub fn points(&self) -> Vec<PeakPoints> {
        self.lock()
            .iter()
            .map(|(k, peaks)| PeakPoints {
                head: k.head,
                padded: [k.height, k.width],
                planes: peaks.iter().map(|(&n, p)| (n, p.bytes, p.count)).collect(),
            })
            .collect()
    }

    /// Starts over from `points` (a calibration cache's), as if they had just been measured.
    pub fn seed(&self, points: &[PeakPoints]) {
        let mut g = self.lock();
        g.clear();
        for p in points {
            let key = Key {
                head: p.head,
                height: p.padded[0],
                width: p.padded[1],
            };
            let peaks = g.entry(key).or_default();
            for &(n, bytes, count) in &p.planes {
                peaks.insert(n, Peak { bytes, count });
            }
        }
    }

    /// The model as learned so far, for `/v1/model`: each size's and plane count's peak.
    pub fn snapshot(&self) -> Vec<MemoryEntry> {
        let g = self.lock();
        g.iter()
            .flat_map(|(k, peaks)| {
                peaks.iter().map(move |(&planes, p)| MemoryEntry {
                    head: k.head.as_str().to_string(),
                    padded: [k.height, k.width],
                    planes,
                    peak_mib: (p.bytes / (1 << 20) as f64 * 10.0).round() / 10.0,
                    samples: p.count,
                })
            })
            .collect()
    }
}

/// What other sizes' lines `(pixels, (fixed, per_plane))` say of any size: `fixed = a + b · pixels`
/// (least squares; through the origin when that would give a negative `a`) and `per_plane = c ·
/// pixels`, as `(a, b, c)`. Two sizes at least: from one, a part that does not grow with the pixels
/// (threads' arenas, a run's bookkeeping) cannot be told from one that does, and scaling it with
/// the pixels overstates a large size many times (the warm-up's 288x384 scaled to 3840x2304 said
/// 60 GB of a full-mode request that peaks near 9).
fn across_sizes(lines: &[(f64, (f64, f64))]) -> Option<(f64, f64, f64)> {
    let mut sizes: Vec<f64> = lines.iter().map(|l| l.0).collect();
    sizes.dedup();
    if sizes.len() < 2 {
        return None;
    }
    let n = lines.len() as f64;
    let (sx, sy) = lines
        .iter()
        .fold((0.0, 0.0), |(sx, sy), &(px, (f, _))| (sx + px, sy + f));
    let (mx, my) = (sx / n, sy / n);
    let (mut sxx, mut sxy, mut spp, mut sps) = (0.0, 0.0, 0.0, 0.0);
    for &(px, (f, s)) in lines {
        sxx += (px - mx) * (px - mx);
        sxy += (px - mx) * (f - my);
        spp += px * px;
        sps += px * s;
    }
    let c = (sps / spp).max(0.0);
    let b = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    let a = my - b * mx;
    let (a, b) = if a < 0.0 || b < 0.0 {
        let fp: f64 = lines.iter().map(|&(px, (f, _))| px * f).sum();
        (0.0, (fp / spp).max(0.0))
    } else {
        (a, b)
    };
    Some((a, b, c))
}

/// `(fixed, per_plane)` through a size's peaks: least squares over two or more plane counts (both
/// clamped at 0); None with fewer.
fn fit(peaks: &BTreeMap<u32, Peak>) -> Option<(f64, f64)> {
    if peaks.len() < 2 {
        return None;
    }
    crate::budget::weighted_line(
        peaks
            .iter()
            .map(|(&n, p)| (n as f64, p.bytes, p.count.min(8) as f64)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_peaks_predict_what_the_measured_ones_did() {
        let m = PeakModel::default();
        m.observe(CostHead::Binary, (288, 384), 1, 40 << 20);
        m.observe(CostHead::Binary, (288, 384), 5, 90 << 20);
        m.observe(CostHead::Binary, (144, 192), 1, 12 << 20);
        m.observe(CostHead::Binary, (144, 192), 5, 25 << 20);
        let points = m.points();
        let json = serde_json::to_string(&points).unwrap();
        assert!(json.contains("\"binary\""), "{json}");
        let seeded = PeakModel::default();
        seeded.observe(CostHead::Continuous, (288, 384), 3, 1 << 20);
        seeded.seed(&serde_json::from_str::<Vec<PeakPoints>>(&json).unwrap());
        assert_eq!(seeded.points(), points);
        for (size, planes) in [((288, 384), 9), ((576, 768), 2)] {
            assert_eq!(
                seeded.predict(CostHead::Binary, size, planes),
                m.predict(CostHead::Binary, size, planes)
            );
        }
        assert_eq!(seeded.predict(CostHead::Continuous, (288, 384), 3), None);
    }

    #[test]
    fn malloc_is_tuned_once_and_an_operators_tunables_are_kept() {
        let ours = MALLOC_TUNABLES.to_string();
        assert_eq!(decide("", false, true), Err(ours.clone()));
        assert_eq!(
            decide("glibc.rtld.nns=2", false, true),
            Err(format!("glibc.rtld.nns=2:{ours}"))
        );
        assert_eq!(decide(&ours, true, true), Ok(MallocTuning::Tuned));
        assert_eq!(
            decide("glibc.malloc.arena_max=2", false, true),
            Ok(MallocTuning::Operator("glibc.malloc.arena_max=2".into()))
        );
        assert!(matches!(
            decide("", false, false),
            Ok(MallocTuning::Default(_))
        ));
        // re-executed, but the tunables did not arrive (a secure-execution start drops them):
        // not executed a second time
        assert!(matches!(
            decide("", true, true),
            Ok(MallocTuning::Default(_))
        ));
    }

    #[test]
    fn the_limit_is_the_cgroups_when_it_is_below_the_machines() {
        let gib = 1u64 << 30;
        let c = choose_limit(Some((4 * gib, "cgroup v2 memory.max")), Some(24 * gib)).unwrap();
        assert_eq!((c.bytes, c.source), (4 * gib, "cgroup v2 memory.max"));
        // an unlimited v1 cgroup reports about 2^63
        let c = choose_limit(Some((1 << 62, "cgroup v1")), Some(24 * gib)).unwrap();
        assert_eq!((c.bytes, c.source), (24 * gib, "MemTotal"));
        assert_eq!(choose_limit(None, None), None);
        assert_eq!(parse_cgroup_limit("max\n"), None);
        assert_eq!(parse_cgroup_limit("2147483648\n"), Some(2 << 30));
        assert_eq!(
            parse_meminfo_total("MemTotal:       24683724 kB\nMemFree: 1 kB\n"),
            Some(24683724 << 10)
        );
    }

    #[test]
    fn the_resident_set_is_read_from_the_status_file() {
        let s = "Name:\tx\nVmHWM:\t  2048 kB\nVmRSS:\t  1024 kB\n";
        assert_eq!(
            parse_status(s),
            Some(Resident {
                now: 1 << 20,
                peak: 2 << 20
            })
        );
        let r = resident().expect("this process's status");
        assert!(r.now > 0 && r.peak >= r.now, "{r:?}");
    }

    #[test]
    fn peaks_rise_at_once_fall_slowly_and_scale_with_pixels() {
        let m = PeakModel::default();
        let h = CostHead::Continuous;
        assert_eq!(m.predict(h, (100, 100), 4), None);
        m.observe(h, (100, 100), 2, 300);
        // one point, nothing to borrow: in proportion to the planes above it
        assert_eq!(m.predict(h, (100, 100), 4), Some(600));
        assert_eq!(m.predict(h, (100, 100), 1), Some(300));
        m.observe(h, (100, 100), 6, 700);
        // the line through (2, 300) and (6, 700): 100 + 100 n
        assert_eq!(m.predict(h, (100, 100), 10), Some(1100));
        // four times the pixels, never measured: the line scaled
        assert_eq!(m.predict(h, (200, 200), 10), Some(4400));
        // measured once at 1 plane: its point, and the slope scaled (400 per plane)
        m.observe(h, (200, 200), 1, 1000);
        assert_eq!(m.predict(h, (200, 200), 3), Some(1800));
        // a larger peak at once, a smaller one a quarter of the way
        m.observe(h, (100, 100), 2, 500);
        m.observe(h, (100, 100), 2, 100);
        let e = m.snapshot();
        assert_eq!(e.len(), 3);
        assert_eq!(e[0].samples, 3);
        assert!(m.predict(h, (100, 100), 2).unwrap() > 300);
        // other heads know nothing of it
        assert_eq!(m.predict(CostHead::Binary, (100, 100), 1), None);
        // two sizes with lines: a part that does not grow with the pixels is told apart
        let m = PeakModel::default();
        for (side, fixed) in [(100u32, 1000.0), (200, 1600.0)] {
            // fixed = 800 + 0.02 px, per plane = 0.01 px
            let px = (side * side) as f64;
            for n in [2u32, 6] {
                m.observe(
                    h,
                    (side, side),
                    n as usize,
                    (fixed + 0.01 * px * n as f64) as u64,
                );
            }
        }
        // 400x400: 800 + 3200 + 1600 n
        let p = m.predict(h, (400, 400), 10).unwrap();
        assert!(p.abs_diff(20000) <= 2, "{p}");
    }
}
