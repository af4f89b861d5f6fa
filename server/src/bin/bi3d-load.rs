//! Load generator for a running bi3d-server: N concurrent clients in a closed loop, or a fixed arrival
//! rate (open loop), over a mix of modes, for a bounded time or request count. Prints throughput,
//! latency percentiles, failures, and the server-side batch sizes it saw on /metrics during the run.
//!
//! `bi3d-load --url http://127.0.0.1:8000 --clients 8 --duration 30 --mix binary,quantized4`

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

mod common;

use clap::Parser;
use common::pct;
use reqwest::multipart::{Form, Part};

#[derive(Parser, Clone)]
#[command(about = "Drive a running bi3d-server and report throughput, latency and batch sizes")]
struct Args {
    /// Base URL of the HTTP API.
    #[arg(long, default_value = "http://127.0.0.1:8000")]
    url: String,
    /// A folder with left.png and right.png.
    #[arg(long, default_value = "tests/data/middlebury2001_tsukuba")]
    pair: PathBuf,
    /// Concurrent clients (closed loop: each sends its next request when the last one is answered).
    #[arg(long, default_value_t = 8)]
    clients: usize,
    /// Open loop instead: this many requests per second, whatever the answers take (0: closed loop).
    #[arg(long, default_value_t = 0.0)]
    rate: f64,
    /// Run this long, seconds ...
    #[arg(long, default_value_t = 30.0)]
    duration: f64,
    /// ... or stop after this many requests (0: no limit).
    #[arg(long, default_value_t = 0)]
    requests: u64,
    /// Modes, round robin: binary, quantized4, quantized8, quantized16, selective, full, or a raw query.
    #[arg(long, value_delimiter = ',', default_value = "binary,quantized4")]
    mix: Vec<String>,
    /// Requests before measuring (not counted).
    #[arg(long, default_value_t = 2)]
    warmup: u64,
    /// A label for the results line (e.g. "batching on").
    #[arg(long, default_value = "")]
    label: String,
}

fn query(mode: &str) -> String {
    match mode {
        "binary" => "mode=binary&disparity=9&format=json".into(),
        "quantized4" => "mode=quantized&levels=4&format=json".into(),
        "quantized8" => "mode=quantized&levels=8&format=json".into(),
        "quantized16" => "mode=quantized&levels=16&format=json".into(),
        "selective" => "mode=selective&min=3&max=21&format=json".into(),
        "full" => "mode=full&format=json".into(),
        raw => raw.to_string(),
    }
}

struct Sample {
    latency: Duration,
    ok: bool,
    status: u16,
}

async fn one(client: &reqwest::Client, url: &str, left: &[u8], right: &[u8]) -> Sample {
    let form = Form::new()
        .part("left", Part::bytes(left.to_vec()).file_name("l.png"))
        .part("right", Part::bytes(right.to_vec()).file_name("r.png"));
    let t = Instant::now();
    match client.post(url).multipart(form).send().await {
        Ok(r) => {
            let status = r.status().as_u16();
            let _ = r.bytes().await;
            Sample {
                latency: t.elapsed(),
                ok: status == 200,
                status,
            }
        }
        Err(_) => Sample {
            latency: t.elapsed(),
            ok: false,
            status: 0,
        },
    }
}

/// One stage's batch-size histogram: stage, sum, count, (upper bound, cumulative count) buckets.
type BatchStats = (String, f64, f64, Vec<(f64, f64)>);

/// Histogram sums and counts of `bi3d_batch_size{stage}` from /metrics text.
fn batch_stats(text: &str) -> Vec<BatchStats> {
    let mut out: Vec<BatchStats> = Vec::new();
    for line in text.lines().filter(|l| l.starts_with("bi3d_batch_size")) {
        let stage = line
            .split("stage=\"")
            .nth(1)
            .and_then(|s| s.split('"').next())
            .unwrap_or("")
            .to_string();
        let value: f64 = line
            .rsplit(' ')
            .next()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0);
        let idx = match out.iter().position(|(s, ..)| *s == stage) {
            Some(i) => i,
            None => {
                out.push((stage.clone(), 0.0, 0.0, Vec::new()));
                out.len() - 1
            }
        };
        if line.starts_with("bi3d_batch_size_sum") {
            out[idx].1 = value;
        } else if line.starts_with("bi3d_batch_size_count") {
            out[idx].2 = value;
        } else if line.starts_with("bi3d_batch_size_bucket") {
            let le = line
                .split("le=\"")
                .nth(1)
                .and_then(|s| s.split('"').next())
                .unwrap_or("+Inf");
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().unwrap_or(f64::INFINITY)
            };
            out[idx].3.push((le, value));
        }
    }
    out
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let (left, right) = common::read_pair(&a.pair)?;
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(a.clients.max(16))
        .build()?;
    let urls: Arc<Vec<String>> = Arc::new(
        a.mix
            .iter()
            .map(|m| format!("{}/depth?{}", a.url, query(m)))
            .collect(),
    );
    for i in 0..a.warmup {
        let s = one(&client, &urls[i as usize % urls.len()], &left, &right).await;
        anyhow::ensure!(s.ok, "warm-up request failed with HTTP {}", s.status);
    }
    let before = client
        .get(format!("{}/metrics", a.url))
        .send()
        .await?
        .text()
        .await?;
    let deadline = Instant::now() + Duration::from_secs_f64(a.duration);
    let issued = Arc::new(AtomicU64::new(0));
    let started = Instant::now();
    let mut tasks = Vec::new();
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Sample>();
    if a.rate > 0.0 {
        // open loop: arrivals on a fixed schedule, each in its own task
        let period = Duration::from_secs_f64(1.0 / a.rate);
        let mut next = Instant::now();
        let mut i = 0u64;
        while Instant::now() < deadline && (a.requests == 0 || i < a.requests) {
            tokio::time::sleep_until(next.into()).await;
            let (client, urls, left, right, tx) = (
                client.clone(),
                urls.clone(),
                left.clone(),
                right.clone(),
                tx.clone(),
            );
            tasks.push(tokio::spawn(async move {
                let s = one(&client, &urls[i as usize % urls.len()], &left, &right).await;
                let _ = tx.send(s);
            }));
            i += 1;
            next += period;
        }
    } else {
        for c in 0..a.clients {
            let (client, urls, left, right, tx, issued) = (
                client.clone(),
                urls.clone(),
                left.clone(),
                right.clone(),
                tx.clone(),
                issued.clone(),
            );
            let limit = a.requests;
            tasks.push(tokio::spawn(async move {
                let mut k = c;
                while Instant::now() < deadline {
                    let n = issued.fetch_add(1, Ordering::Relaxed);
                    if limit > 0 && n >= limit {
                        break;
                    }
                    let s = one(&client, &urls[k % urls.len()], &left, &right).await;
                    k += 1;
                    if tx.send(s).is_err() {
                        break;
                    }
                }
            }));
        }
    }
    drop(tx);
    for t in tasks {
        let _ = t.await;
    }
    let elapsed = started.elapsed().as_secs_f64();
    let mut lat = Vec::new();
    let mut failures = std::collections::BTreeMap::<u16, u64>::new();
    while let Ok(s) = rx.try_recv() {
        if s.ok {
            lat.push(s.latency.as_secs_f64() * 1e3);
        } else {
            *failures.entry(s.status).or_default() += 1;
        }
    }
    lat.sort_by(|x, y| x.total_cmp(y));
    let after = client
        .get(format!("{}/metrics", a.url))
        .send()
        .await?
        .text()
        .await?;
    let (b0, b1) = (batch_stats(&before), batch_stats(&after));
    let loop_kind = if a.rate > 0.0 {
        format!("open loop {:.1} req/s", a.rate)
    } else {
        format!("{} clients closed loop", a.clients)
    };
    println!(
        "{}{loop_kind}, mix {}: {} ok in {elapsed:.1} s = {:.2} req/s; latency ms p50 {:.0} p90 {:.0} p99 {:.0} (p99/p50 {:.2}); failures {:?}",
        if a.label.is_empty() { String::new() } else { format!("[{}] ", a.label) },
        a.mix.join("+"),
        lat.len(),
        lat.len() as f64 / elapsed,
        pct(&lat, 0.5),
        pct(&lat, 0.9),
        pct(&lat, 0.99),
        pct(&lat, 0.99) / pct(&lat, 0.5),
        failures
    );
    for (stage, sum, count, buckets) in &b1 {
        let (s0, c0, bk0) = b0
            .iter()
            .find(|(s, ..)| s == stage)
            .map(|(_, s, c, b)| (*s, *c, b.clone()))
            .unwrap_or((0.0, 0.0, vec![]));
        let runs = count - c0;
        if runs <= 0.0 {
            continue;
        }
        let single = buckets
            .iter()
            .find(|(le, _)| *le == 1.0)
            .map(|(_, v)| *v)
            .unwrap_or(0.0)
            - bk0
                .iter()
                .find(|(le, _)| *le == 1.0)
                .map(|(_, v)| *v)
                .unwrap_or(0.0);
        println!(
            "  server {stage}: {runs:.0} batches, mean size {:.2}, {:.0}% of batches larger than 1",
            (sum - s0) / runs,
            100.0 * (runs - single) / runs
        );
    }
    Ok(())
}
