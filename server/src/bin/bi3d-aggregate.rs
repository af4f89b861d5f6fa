//! The aggregated head alone, over plane confidences saved by `python -m bi3d_model plane-cache` (a folder of scenes with their
//! `planes.json`):
//! how its parameters were chosen (a grid of parameter sets scored on generated scenes) and what it
//! costs (milliseconds per scene, on this machine's cores).
//!
//! `bi3d-aggregate --scenes runs/sgm/tune --grid grid.json`
//!
//! Each scene folder holds `conf.npy` (float32 `[N,H,W]`, the binary head's monotone confidences at
//! the planes of `planes.json`), `left.npy` (float32 `[H,W,3]` in [0, 1]) and `gt.npy` (float32
//! `[H,W]`, NaN where unknown). `--grid` is a JSON list of parameter sets (`SgmParams`); each prints
//! its mean EPE, bad-1/2/3 and D1 over the scenes and the median time of the aggregation and of σ
//! (`depth::uncertainty`) per scene, as one JSON line. `--out DIR` writes each scene's
//! disparity (`<scene>.npy`) for the first set.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use bi3d_api::aggregate::SgmParams;
use bi3d_server::codec::decode::RgbImage;
use bi3d_server::depth::aggregate::{aggregate, CostTable};
use bi3d_server::depth::uncertainty;
use clap::Parser;

#[derive(Parser)]
#[command(about = "The aggregated head over saved plane confidences: scores and timings")]
struct Args {
    /// A folder of scene folders.
    #[arg(long)]
    scenes: PathBuf,
    /// A JSON file with a list of parameter sets.
    #[arg(long)]
    grid: PathBuf,
    /// Largest disparity of the bins, px.
    #[arg(long, default_value_t = 192)]
    max_disparity: u32,
    /// Write the first set's disparities here.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// A little-endian float32 C-order `.npy`: (shape, values).
fn read_npy(path: &Path) -> anyhow::Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).with_context(|| path.display().to_string())?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        bail!("{}: not a .npy file", path.display());
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
    };
    let header = std::str::from_utf8(&bytes[start..start + hlen])?;
    if !header.contains("'<f4'") || header.contains("'fortran_order': True") {
        bail!(
            "{}: want little-endian float32 in C order, got {header}",
            path.display()
        );
    }
    let shape_text = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .context("no shape")?;
    let shape: Vec<usize> = shape_text
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()?;
    let data = &bytes[start + hlen..];
    let values = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((shape, values))
}

fn write_npy(path: &Path, h: usize, w: usize, values: &[f32]) -> anyhow::Result<()> {
    let bytes = bi3d_server::codec::encode::npy_f32(&[h, w], values);
    std::fs::write(path, bytes).with_context(|| path.display().to_string())
}

struct Scene {
    name: String,
    conf: Vec<f32>,
    image: RgbImage,
    gt: Vec<f32>,
}

#[derive(Default)]
struct Score {
    epe: f64,
    bad: [f64; 3],
    d1: f64,
}

/// The evaluation's figures (`bi3d_model.evaluate.disparity_metrics`) on pixels with ground truth in
/// [0, max].
fn score(pred: &[f32], gt: &[f32], max: f32) -> Score {
    let mut s = Score::default();
    let mut n = 0usize;
    for (&p, &g) in pred.iter().zip(gt) {
        if !(g.is_finite() && (0.0..=max).contains(&g)) {
            continue;
        }
        n += 1;
        let e = if p.is_finite() {
            (p as f64 - g as f64).abs()
        } else {
            f64::INFINITY
        };
        s.epe += if e.is_finite() { e } else { max as f64 };
        for (i, t) in [1.0, 2.0, 3.0].iter().enumerate() {
            s.bad[i] += (e > *t) as u8 as f64;
        }
        s.d1 += (e > 3.0 && e > 0.05 * g as f64) as u8 as f64;
    }
    let n = n.max(1) as f64;
    Score {
        epe: s.epe / n,
        bad: s.bad.map(|b| 100.0 * b / n),
        d1: 100.0 * s.d1 / n,
    }
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let planes: Vec<u32> = serde_json::from_str(
        &std::fs::read_to_string(a.scenes.join("planes.json")).context("planes.json")?,
    )?;
    let mids = bi3d_api::planes::bin_midpoints(&planes, a.max_disparity);
    let grid: Vec<SgmParams> = serde_json::from_str(&std::fs::read_to_string(&a.grid)?)?;
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&a.scenes)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("conf.npy").exists())
        .collect();
    dirs.sort();
    let scenes = dirs
        .iter()
        .map(|d| {
            let (cs, conf) = read_npy(&d.join("conf.npy"))?;
            let (ls, left) = read_npy(&d.join("left.npy"))?;
            let (_, gt) = read_npy(&d.join("gt.npy"))?;
            if cs.len() != 3 || cs[0] != planes.len() || ls[..2] != cs[1..] {
                bail!("{}: conf {cs:?} and left {ls:?} do not match", d.display());
            }
            Ok(Scene {
                name: d.file_name().unwrap_or_default().to_string_lossy().into(),
                conf,
                image: RgbImage {
                    height: cs[1] as u32,
                    width: cs[2] as u32,
                    pixels: left,
                },
                gt,
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out)?;
    }
    for (i, params) in grid.iter().enumerate() {
        params.check().map_err(anyhow::Error::msg)?;
        let table = CostTable::new(params);
        let mut total = Score::default();
        let (mut ms, mut sigma_ms) = (Vec::new(), Vec::new());
        for s in &scenes {
            let t = Instant::now();
            let r = aggregate(&s.conf, &planes, &mids, &s.image, params, &table);
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            // the uncertainty every answer carries, from the same confidences
            let t = Instant::now();
            let px = (s.image.width * s.image.height) as usize;
            let sigma = uncertainty::sigma(&s.conf, &planes, a.max_disparity, px, 1.0);
            sigma_ms.push(t.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(sigma);
            let sc = score(&r.disparity, &s.gt, a.max_disparity as f32);
            total.epe += sc.epe;
            total.d1 += sc.d1;
            for k in 0..3 {
                total.bad[k] += sc.bad[k];
            }
            if let (Some(out), 0) = (&a.out, i) {
                let (h, w) = (s.image.height as usize, s.image.width as usize);
                write_npy(&out.join(format!("{}.npy", s.name)), h, w, &r.disparity)?;
            }
        }
        let n = scenes.len().max(1) as f64;
        ms.sort_by(f64::total_cmp);
        sigma_ms.sort_by(f64::total_cmp);
        println!(
            "{}",
            serde_json::json!({
                "params": params,
                "scenes": scenes.len(),
                "epe": total.epe / n,
                "bad1": total.bad[0] / n,
                "bad2": total.bad[1] / n,
                "bad3": total.bad[2] / n,
                "d1": total.d1 / n,
                "median_ms": ms.get(ms.len() / 2).copied().unwrap_or(f64::NAN),
                "sigma_median_ms": sigma_ms.get(sigma_ms.len() / 2).copied().unwrap_or(f64::NAN),
            })
        );
    }
    Ok(())
}
