//! The calibration cache (`--calibration-cache DIR`): the first points of the latency budget's cost
//! model and of the host-memory model, as the warm-up's calibration runs measured them, kept in a
//! file named by what they were measured with, so that a later start with the same binary, bundle,
//! ONNX Runtime library, CPU and work settings takes them instead of measuring again.
//!
//! The key is the whole text of what was measured with (the caller's, see `lib.rs`); the file's
//! name is its hash, and the file holds the key itself, so a hash that collides is a miss, never a
//! wrong reuse. A missing, unreadable or foreign file is measured over (and rewritten); a file is
//! written whole to a temporary name and renamed, so two servers calibrating at once each leave a
//! complete file.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::budget::CostPoints;
use crate::memory::PeakPoints;

const FORMAT: &str = "bi3d-calibration/1";

/// Where a start's calibration is kept, and what it is measured with.
#[derive(Debug, Clone)]
pub struct CalibrationCache {
    dir: PathBuf,
    key: String,
}

/// A cache file's contents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Saved {
    pub format: String,
    pub key: String,
    /// When the points were measured (seconds since the Unix epoch).
    pub measured_unix_s: u64,
    pub cost: Vec<CostPoints>,
    pub memory: Vec<PeakPoints>,
}

/// Why a cache file was not taken.
#[derive(Debug)]
pub enum Miss {
    /// No file for this key yet.
    Absent,
    /// A file that cannot be used (unreadable, another format, another key): measured over.
    Unusable(String),
}

impl CalibrationCache {
    pub fn new(dir: impl Into<PathBuf>, key: impl Into<String>) -> CalibrationCache {
        CalibrationCache {
            dir: dir.into(),
            key: key.into(),
        }
    }

    /// The file this key's points are kept in.
    pub fn path(&self) -> PathBuf {
        self.dir.join(format!(
            "calibration-{:016x}.json",
            fnv1a(self.key.as_bytes())
        ))
    }

    /// The saved points for this key.
    pub fn load(&self) -> Result<Saved, Miss> {
        let path = self.path();
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(Miss::Absent),
            Err(e) => return Err(Miss::Unusable(format!("{}: {e}", path.display()))),
        };
        let saved: Saved = serde_json::from_slice(&bytes)
            .map_err(|e| Miss::Unusable(format!("{}: {e}", path.display())))?;
        if saved.format != FORMAT {
            return Err(Miss::Unusable(format!(
                "{}: format {:?}, not {FORMAT:?}",
                path.display(),
                saved.format
            )));
        }
        if saved.key != self.key {
            return Err(Miss::Unusable(format!(
                "{}: measured with other settings (a hash collision)",
                path.display()
            )));
        }
        if saved.cost.is_empty() {
            return Err(Miss::Unusable(format!(
                "{}: no cost points",
                path.display()
            )));
        }
        Ok(saved)
    }

    /// Keeps `cost` and `memory`, measured now, for this key; returns the file.
    pub fn save(&self, cost: Vec<CostPoints>, memory: Vec<PeakPoints>) -> std::io::Result<PathBuf> {
        let saved = Saved {
            format: FORMAT.into(),
            key: self.key.clone(),
            measured_unix_s: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            cost,
            memory,
        };
        std::fs::create_dir_all(&self.dir)?;
        let path = self.path();
        let tmp = tmp_name(&path);
        std::fs::write(&tmp, serde_json::to_vec_pretty(&saved)?)?;
        std::fs::rename(&tmp, &path).inspect_err(|_| {
            let _ = std::fs::remove_file(&tmp);
        })?;
        Ok(path)
    }
}

/// A temporary name beside `path`, this process's own.
fn tmp_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}.tmp", std::process::id()));
    path.with_file_name(name)
}

/// 64-bit FNV-1a: a hash that stays the same across builds and Rust versions (the file name).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::budget::CostHead;

    fn points() -> (Vec<CostPoints>, Vec<PeakPoints>) {
        (
            vec![CostPoints {
                head: CostHead::Binary,
                padded: [288, 384],
                samples: 2,
                planes: vec![(1, 120.5, 1), (4, 300.25, 1)],
            }],
            vec![PeakPoints {
                head: CostHead::Aggregated,
                padded: [144, 192],
                planes: vec![(9, 1.5e7, 1)],
            }],
        )
    }

    #[test]
    fn a_saved_calibration_is_loaded_by_its_key_only() {
        let dir = std::env::temp_dir().join(format!("bi3d-calib-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let a = CalibrationCache::new(&dir, "settings A");
        assert!(matches!(a.load(), Err(Miss::Absent)));
        let (cost, memory) = points();
        let path = a.save(cost.clone(), memory.clone()).unwrap();
        let saved = a.load().unwrap();
        assert_eq!((saved.cost, saved.memory), (cost.clone(), memory.clone()));
        // other settings: another file
        let b = CalibrationCache::new(&dir, "settings B");
        assert_ne!(b.path(), path);
        assert!(matches!(b.load(), Err(Miss::Absent)));
        // a file under this key's name that holds another key (a collision) is not taken
        std::fs::copy(&path, b.path()).unwrap();
        assert!(matches!(b.load(), Err(Miss::Unusable(m)) if m.contains("other settings")));
        // a damaged file is not taken, and saving again mends it
        std::fs::write(&path, b"{\"format\":").unwrap();
        assert!(matches!(a.load(), Err(Miss::Unusable(_))));
        a.save(cost, memory).unwrap();
        assert!(a.load().is_ok());
        // nothing temporary is left beside the files
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert!(names.iter().all(|n| n.ends_with(".json")), "{names:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_file_name_is_stable() {
        // FNV-1a's published test vector: the name must not change between builds
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
