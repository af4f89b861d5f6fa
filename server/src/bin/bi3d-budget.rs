//! Latency-budget table for a running bi3d-server: for each budget, with the server idle and with
//! busy background clients, the planes the budget granted and the latency measured.
//!
//! `bi3d-budget --url http://127.0.0.1:8000 --pair runs/bench/kitti/synth_1000000000 --budgets 100,250,500,1000`
//!
//! One measuring client sends budgeted requests one after another; `--busy` clients (closed loop,
//! unbudgeted `--busy-query`) load the server meanwhile. Latency is the client's, from sending the
//! upload to the last byte of the answer (the budget counts from the upload's arrival, so this is a
//! little longer on loopback).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

mod common;

use clap::Parser;
use common::pct;
use reqwest::multipart::{Form, Part};

#[derive(Parser)]
#[command(about = "Planes granted and latency for latency budgets, idle and under load")]
struct Args {
    #[arg(long, default_value = "http://127.0.0.1:8000")]
    url: String,
    /// A folder with left.png and right.png.
    #[arg(long)]
    pair: PathBuf,
    /// Budgets, ms.
    #[arg(long, value_delimiter = ',', default_value = "100,250,500,1000")]
    budgets: Vec<f64>,
    /// The budgeted requests' queries (without budget_ms), one table block each.
    #[arg(
        long,
        value_delimiter = ';',
        default_value = "mode=quantized&levels=16&format=json;mode=full&format=json"
    )]
    queries: Vec<String>,
    /// Background client counts to measure at (0: idle).
    #[arg(long, value_delimiter = ',', default_value = "0,4")]
    busy: Vec<usize>,
    /// What the background clients send.
    #[arg(long, default_value = "mode=quantized&levels=4&format=json")]
    busy_query: String,
    /// Budgeted requests per cell.
    #[arg(long, default_value_t = 12)]
    requests: usize,
}

fn form(left: &[u8], right: &[u8]) -> Form {
    Form::new()
        .part("left", Part::bytes(left.to_vec()).file_name("l.png"))
        .part("right", Part::bytes(right.to_vec()).file_name("r.png"))
}

struct Sample {
    ms: f64,
    status: u16,
    planes: Option<u32>,
    asked: Option<u32>,
    predicted: Option<f64>,
    /// binary / quantized: the factor the pair ran upsampled by, and what `upscale` came to before
    /// the budget
    upscale: Option<u32>,
    upscale_asked: Option<u32>,
    /// A refusal's body (its code and reason).
    error: Option<String>,
}

async fn one(client: &reqwest::Client, url: &str, left: &[u8], right: &[u8]) -> Sample {
    let t = Instant::now();
    let r = client.post(url).multipart(form(left, right)).send().await;
    let Ok(r) = r else {
        return Sample {
            ms: t.elapsed().as_secs_f64() * 1e3,
            status: 0,
            planes: None,
            asked: None,
            predicted: None,
            upscale: None,
            upscale_asked: None,
            error: None,
        };
    };
    let status = r.status().as_u16();
    let h = |k: &str| {
        r.headers()
            .get(k)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string)
    };
    let planes = h("x-bi3d-planes-used").and_then(|v| v.parse().ok());
    let asked = h("x-bi3d-planes-asked").and_then(|v| v.parse().ok());
    let predicted = h("x-bi3d-predicted-ms").and_then(|v| v.parse().ok());
    let upscale = h("x-bi3d-upscale").and_then(|v| v.parse().ok());
    let upscale_asked = h("x-bi3d-upscale-asked").and_then(|v| v.parse().ok());
    let body = r.bytes().await.unwrap_or_default();
    let error = (status != 200).then(|| String::from_utf8_lossy(&body).into_owned());
    Sample {
        ms: t.elapsed().as_secs_f64() * 1e3,
        status,
        planes,
        asked,
        predicted,
        upscale,
        upscale_asked,
        error,
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let (left, right) = common::read_pair(&a.pair)?;
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(32)
        .timeout(Duration::from_secs(120))
        .build()?;
    println!(
        "| query | busy clients | budget ms | answered | budget_too_small | planes granted (of asked) | upscale run (of asked) | p50 ms | p95 ms | p95 / budget | mean predicted ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for q in &a.queries {
        for &busy in &a.busy {
            // background load
            let stop = Arc::new(AtomicBool::new(false));
            let mut bg = Vec::new();
            for _ in 0..busy {
                let (client, left, right, stop) =
                    (client.clone(), left.clone(), right.clone(), stop.clone());
                let url = format!("{}/depth?{}", a.url, a.busy_query);
                bg.push(tokio::spawn(async move {
                    while !stop.load(Ordering::Relaxed) {
                        let _ = one(&client, &url, &left, &right).await;
                    }
                }));
            }
            if busy > 0 {
                // let the background reach its steady state (and the server learn it)
                tokio::time::sleep(Duration::from_secs(5)).await;
            }
            for &b in &a.budgets {
                let url = format!("{}/depth?{q}&budget_ms={b}", a.url);
                let mut lat = Vec::new();
                let mut planes = Vec::new();
                let mut predicted = Vec::new();
                let mut factors = Vec::new();
                let mut factor_asked = None;
                let mut first_error = None;
                let (mut rejected, mut asked, mut other) = (0, 0, 0);
                for _ in 0..a.requests {
                    let s = one(&client, &url, &left, &right).await;
                    match s.status {
                        200 => {
                            lat.push(s.ms);
                            planes.extend(s.planes);
                            predicted.extend(s.predicted);
                            asked = s.asked.unwrap_or(asked);
                            factors.extend(s.upscale);
                            factor_asked = s.upscale_asked.or(factor_asked);
                        }
                        422 => rejected += 1,
                        _ => other += 1,
                    }
                    if first_error.is_none() {
                        first_error = s.error;
                    }
                }
                lat.sort_by(|x, y| x.total_cmp(y));
                planes.sort();
                let granted = match (planes.first(), planes.last()) {
                    (Some(lo), Some(hi)) if lo == hi => format!("{lo} (of {asked})"),
                    (Some(lo), Some(hi)) => {
                        format!(
                            "{lo}–{hi}, median {} (of {asked})",
                            planes[planes.len() / 2]
                        )
                    }
                    _ => "–".into(),
                };
                factors.sort();
                let upscale = match (factors.first(), factors.last(), factor_asked) {
                    (Some(lo), Some(hi), Some(of)) if lo == hi => format!("{lo}× (of {of}×)"),
                    (Some(lo), Some(hi), Some(of)) => format!("{lo}–{hi}× (of {of}×)"),
                    _ => "–".into(),
                };
                let mean_pred = if predicted.is_empty() {
                    f64::NAN
                } else {
                    predicted.iter().sum::<f64>() / predicted.len() as f64
                };
                let num = |v: f64, digits: usize| {
                    if v.is_finite() {
                        format!("{v:.digits$}")
                    } else {
                        "–".to_string()
                    }
                };
                println!(
                    "| `{q}` | {busy} | {b} | {} | {rejected}{} | {granted} | {upscale} | {} | {} | {} | {} |",
                    lat.len(),
                    if other > 0 {
                        format!(" (+{other} other failures)")
                    } else {
                        String::new()
                    },
                    num(pct(&lat, 0.5), 0),
                    num(pct(&lat, 0.95), 0),
                    num(pct(&lat, 0.95) / b, 2),
                    num(mean_pred, 0)
                );
                if let Some(e) = first_error {
                    eprintln!("budget {b} ms, {busy} busy clients: first refusal {e}");
                }
            }
            stop.store(true, Ordering::Relaxed);
            for t in bg {
                let _ = t.await;
            }
        }
    }
    Ok(())
}
