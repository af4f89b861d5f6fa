//! Latency per mode on one stereo pair, in-process (no network): decode, FeatNet, planes, head, encode,
//! and a least-squares fit of total time = fixed + per-plane x planes over the binary/quantized runs.
//!
//! `bi3d-bench --model models/bi3d-small-synth --pair tests/data/flyingthings3d_TRAIN_A_0000_0006`

use std::path::PathBuf;
use std::time::Instant;

use bi3d_api::{DepthParams, OutputFormat};
use bi3d_server::codec::decode::{both_views, decode_encoded};
use bi3d_server::config::Config;
use bi3d_server::engine::peak::Operands;
use bi3d_server::engine::runtime;
use bi3d_server::metrics::Metrics;
use bi3d_server::service::{Admit, Call, Output, Transport, Work};
use clap::Parser;

#[derive(Parser)]
#[command(about = "Latency of every Bi3D mode on one stereo pair, split by stage")]
struct Args {
    /// Model bundle (default: the shipped one).
    #[arg(long)]
    model: Option<PathBuf>,
    /// A folder with left.png and right.png.
    #[arg(long, default_value = "tests/data/flyingthings3d_TRAIN_A_0000_0006")]
    pair: PathBuf,
    /// Timed repetitions per mode (the table shows the median).
    #[arg(long, default_value_t = 5)]
    repeat: usize,
    /// ONNX Runtime intra-op threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    intra_threads: usize,
    /// Execution provider (cpu, openvino, cuda, tensorrt).
    #[arg(long, default_value = "cpu")]
    execution_provider: String,
    /// Inference precision (auto, bf16, f32, int8).
    #[arg(long, default_value = "auto")]
    inference_precision: String,
    /// ONNX Runtime library (default: as the server finds it for the provider).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// The peak the stages' throughput is measured against, GFLOP/s (default: this machine's
    /// matrix-product peak at the precision the graphs run in, measured in the same sitting).
    #[arg(long)]
    peak_gflops: Option<f64>,
    /// Side of the square products the peaks are measured with.
    #[arg(long, default_value_t = 1024)]
    peak_size: usize,
    /// Also time full mode (65 planes and the continuous head; slow on a CPU).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    full: bool,
    /// Who computes the per-pair matching cost in the timed modes (auto, kernel, graph).
    #[arg(long, default_value = "auto")]
    pair_cost: String,
    /// Who computes the binary head's SegRefine in the timed modes (auto, kernel, graph).
    #[arg(long, default_value = "auto")]
    segrefine: String,
    /// Who builds SegNet's canvas and cues in the timed modes (auto, kernel, graph).
    #[arg(long, default_value = "auto")]
    segnet_canvas: String,
}

#[derive(Default, Clone, Copy)]
struct Row {
    decode: f64,
    featnet: f64,
    planes: f64,
    head: f64,
    encode: f64,
    total: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The CPU's model and the flags that decide which kernels run, from /proc/cpuinfo.
fn machine() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flags: Vec<&str> = runtime::cpu_flags(&info).collect();
    let has = |f: &str| flags.contains(&f);
    let list: Vec<String> = [
        ("avx2", "AVX2"),
        ("avx512f", "AVX-512"),
        ("avx512_bf16", "AVX512-BF16"),
        ("avx512_vnni", "AVX512-VNNI"),
        ("avx_vnni", "AVX-VNNI"),
        ("amx_bf16", "AMX-BF16"),
        ("amx_int8", "AMX-INT8"),
    ]
    .iter()
    .map(|(f, name)| format!("{name} {}", if has(f) { "yes" } else { "no" }))
    .collect();
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!(
        "{} ({cpus} CPUs for this process): {}",
        runtime::cpu_model(&info).unwrap_or("unknown CPU"),
        list.join(", ")
    )
}

fn main() -> anyhow::Result<()> {
    // as the server runs: malloc's tunables (this re-executes the bench once) and the arena they pick
    bi3d_server::memory::tune_malloc(true);
    bi3d_server::disable_ort_telemetry();
    let a = Args::parse();
    let mut argv = vec![
        "bi3d-server".to_string(),
        "--warmup".into(),
        "none".into(),
        "--execution-provider".into(),
        a.execution_provider.clone(),
        "--inference-precision".into(),
        a.inference_precision.clone(),
    ];
    if let Some(l) = &a.ort_lib {
        argv.extend(["--ort-lib".into(), l.display().to_string()]);
    }
    argv.extend([
        "--intra-threads".into(),
        a.intra_threads.to_string(),
        "--max-batch-wait-us".into(),
        "0".into(),
        "--pair-cost".into(),
        a.pair_cost.clone(),
        "--segrefine".into(),
        a.segrefine.clone(),
        "--segnet-canvas".into(),
        a.segnet_canvas.clone(),
    ]);
    if let Some(m) = &a.model {
        argv.extend(["--model".into(), m.display().to_string()]);
    }
    let config = Config::parse_from(argv);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let service = bi3d_server::build_service(&config, std::sync::Arc::new(Metrics::new()))?;
    // in-process: the requests go through the service's pipeline (unwarmed: the first run of each
    // mode is not counted)
    service.set_ready(true);
    println!("machine: {}", machine());
    // this machine's own peaks, in this sitting: the float product at the graphs' precision on
    // their provider, and int8 on ONNX Runtime's CPU kernels
    let engine = service.engine();
    let provider_peak = engine.matmul_peak(Operands::Float, a.peak_size, 10)?;
    // in f32 on another provider, ONNX Runtime's own CPU product too: the faster is the machine's
    let cpu_peak = (provider_peak.precision == "f32" && provider_peak.provider != "cpu")
        .then(|| engine.matmul_peak(Operands::FloatOnCpu, a.peak_size, 10))
        .transpose()?;
    let int8_peak = engine.matmul_peak(Operands::Int8, a.peak_size, 10)?;
    for p in std::iter::once(&provider_peak)
        .chain(&cpu_peak)
        .chain([&int8_peak])
    {
        println!(
            "matmul peak: {:>5} on {:<8} {n}x{n}x{n}, fastest of 10: {:.0} GFLOP/s",
            p.precision,
            p.provider,
            p.gops,
            n = p.n
        );
    }
    let float_peak = match cpu_peak {
        Some(c) if c.gops > provider_peak.gops => c,
        _ => provider_peak,
    };
    let left_bytes = std::fs::read(a.pair.join("left.png"))?;
    let right_bytes = std::fs::read(a.pair.join("right.png"))?;
    let limit = service.size_limit;
    let left = decode_encoded(&left_bytes, "left", limit)?;
    let (w, h) = (left.width, left.height);
    // the per-pair matching cost at this frame's feature size: the bundle's graph on ONNX
    // Runtime's CPU kernels against the server's kernel, on the same features
    let (hp, wp) = service.bundle().padded_size(h, w);
    let stride = service.bundle().manifest.feature_stride;
    let (fh, fw) = ((hp / stride) as usize, (wp / stride) as usize);
    if let Some(c) = engine.pair_cost_check(fh, fw, 10)? {
        println!(
            "matching cost {:?} -> {} channels, median of 10: graph (ONNX Runtime CPU, f32) {:.1} ms, kernel ({}, {} threads) {:.1} ms = {:.1}x, max |difference| {:.1e}; the timed modes use the {}",
            c.features,
            c.channels,
            c.graph_ms,
            bi3d_server::engine::cost::simd(),
            engine.kernel_threads(),
            c.kernel_ms,
            c.graph_ms / c.kernel_ms,
            c.max_abs_diff,
            engine.pair_cost.as_str()
        );
    }
    // SegRefine at this frame's size: the bundle's graph as the engine would run it, and the kernel
    for planes in [1, 8] {
        if let Some(c) = engine.refine_check(planes, fh, fw, 10)? {
            println!(
                "segrefine {:?} from {fh}x{fw} logits, median of 10: graph (f32) {:.1} ms, kernel ({}, {} threads) {:.1} ms = {:.1}x, max |difference| {:.1e} (mean {:.1e}); the timed modes use the {}",
                c.planes,
                c.graph_ms,
                bi3d_server::engine::cost::simd(),
                engine.kernel_threads(),
                c.kernel_ms,
                c.graph_ms / c.kernel_ms,
                c.max_abs_diff,
                c.mean_abs_diff,
                engine.segrefine.as_str()
            );
        }
    }
    // SegNet's input at this frame's feature size: the segnet graph building it itself against the
    // kernel and the canvas graph, on the engine's provider
    for planes in [1, 8] {
        if let Some(c) = engine.canvas_check(planes, fh, fw, 10)? {
            println!(
                "segnet canvas {:?}, median of 10 on {}: segnet graph (gathers + network) {:.1} ms, kernel ({} threads) {:.1} ms + canvas graph {:.1} ms = {:.2}x, max |difference| {:.1e}; the timed modes use the {}",
                c.canvas,
                engine.provider.as_str(),
                c.segnet_ms,
                engine.kernel_threads(),
                c.kernel_ms,
                c.canvas_graph_ms,
                c.segnet_ms / (c.kernel_ms + c.canvas_graph_ms),
                c.max_abs_diff,
                engine.segnet_canvas.as_str()
            );
        }
    }
    let mut modes: Vec<(String, DepthParams)> = vec![(
        "binary".into(),
        DepthParams {
            mode: Some("binary".into()),
            disparity: Some(30.0),
            format: Some("png".into()),
            ..Default::default()
        },
    )];
    for levels in [2u32, 4, 8, 16] {
        modes.push((
            format!("quantized {levels} levels"),
            DepthParams {
                mode: Some("quantized".into()),
                levels: Some(levels),
                format: Some("png".into()),
                ..Default::default()
            },
        ));
    }
    if service.capabilities.continuous.is_some() {
        // each continuous head the bundle has: the aggregated one's head time is its aggregation
        let heads: &[&str] = match service.capabilities.aggregation {
            Some(_) => &["sgm", "regnet"],
            None => &["regnet"],
        };
        for head in heads {
            modes.push((
                format!("selective 18-60 ({head})"),
                DepthParams {
                    mode: Some("selective".into()),
                    min: Some(18.0),
                    max: Some(60.0),
                    format: Some("png".into()),
                    head: Some(head.to_string()),
                    ..Default::default()
                },
            ));
        }
        for head in heads.iter().filter(|_| a.full) {
            modes.push((
                format!("full 0-192 ({head})"),
                DepthParams {
                    mode: Some("full".into()),
                    format: Some("png".into()),
                    head: Some(head.to_string()),
                    ..Default::default()
                },
            ));
        }
    }
    let mut rows = Vec::new();
    let mut fit = Vec::new();
    for (name, params) in &modes {
        let request = service.validate(params)?;
        assert_eq!(request.format, OutputFormat::Png);
        let planes = request.plan.planes().len();
        let mut samples = Vec::new();
        for i in 0..=a.repeat {
            let bytes = (left_bytes.clone(), right_bytes.clone());
            let t = Instant::now();
            let call = Call {
                transport: Transport::Http,
                output: Output::Encoded,
                admit: Admit::Refuse,
            };
            let work = Ok(Work::Depth(request.clone()));
            let (l, r) = bytes;
            let ans = rt
                .block_on(
                    service
                        .begin(call, request.mode().as_str())
                        .run(work, move || {
                            both_views(
                                || Ok(decode_encoded(&l, "left", limit)?),
                                || Ok(decode_encoded(&r, "right", limit)?),
                            )
                        }),
                )
                .map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
            let wall = t.elapsed();
            let tm = &ans.summary.timings;
            if i > 0 {
                samples.push(Row {
                    decode: tm.decode_ms,
                    featnet: tm.featnet_ms,
                    planes: tm.planes_ms,
                    head: tm.head_ms,
                    encode: tm.encode_ms,
                    total: wall.as_secs_f64() * 1e3,
                });
            }
        }
        let m = |f: fn(&Row) -> f64| median(samples.iter().map(f).collect());
        let row = Row {
            decode: m(|r| r.decode),
            featnet: m(|r| r.featnet),
            planes: m(|r| r.planes),
            head: m(|r| r.head),
            encode: m(|r| r.encode),
            total: m(|r| r.total),
        };
        if !name.starts_with("selective") && !name.starts_with("full") {
            fit.push((planes as f64, row.total));
        }
        rows.push((name.clone(), planes, row));
    }
    println!(
        "model {} on {} ({w}x{h}), provider {} {}, {} intra-op threads, median of {} runs",
        service.summary.name,
        a.pair.display(),
        a.execution_provider,
        service.summary.inference_precision,
        if a.intra_threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        } else {
            a.intra_threads
        },
        a.repeat
    );
    println!(
        "| mode | planes | decode ms | FeatNet ms | planes ms | head ms | encode ms | total ms |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (name, planes, r) in &rows {
        println!(
            "| {name} | {planes} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            r.decode, r.featnet, r.planes, r.head, r.encode, r.total
        );
    }
    // least squares total = a + b * planes
    let n = fit.len() as f64;
    let (sx, sy) = fit.iter().fold((0.0, 0.0), |(x, y), (p, t)| (x + p, y + t));
    let sxx: f64 = fit.iter().map(|(p, _)| p * p).sum();
    let sxy: f64 = fit.iter().map(|(p, t)| p * t).sum();
    let b = (n * sxy - sx * sy) / (n * sxx - sx * sx);
    let a0 = (sy - b * sx) / n;
    println!("fit over binary and quantized: total ≈ {a0:.1} ms fixed + {b:.1} ms per plane");
    // Throughput of a plane (SegNet + SegRefine) from the manifest's MACs per pixel and the fit.
    let manifest: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(
        config.model_dir()?.join("manifest.json"),
    )?)?;
    let macs = &manifest["architecture"]["macs"];
    if let (Some(seg), Some(refine)) = (
        macs["segnet_per_canvas_pixel"].as_f64(),
        macs["segrefine_per_pixel"].as_f64(),
    ) {
        let stride = manifest["feature_stride"].as_f64().unwrap_or(1.0);
        let shift = manifest["max_shift"].as_f64().unwrap_or(0.0);
        let (fh, fw) = (hp as f64 / stride, wp as f64 / stride);
        let plane_macs = seg * fh * (fw + shift) + refine * hp as f64 * wp as f64;
        let gflops = 2.0 * plane_macs / (b * 1e-3) / 1e9;
        // int8 planes (SegNet's convolutions) are judged against the int8 product's peak
        let plane_peak = if service.summary.inference_precision == "int8" {
            &int8_peak
        } else {
            &float_peak
        };
        let peak = a.peak_gflops.unwrap_or(plane_peak.gops);
        println!(
            "per plane: {:.2} GFLOP (SegNet + SegRefine at {hp}x{wp}) in {b:.1} ms = {gflops:.0} GFLOP/s, {:.0} % of this machine's {peak:.0} GFLOP/s {} peak",
            2.0 * plane_macs / 1e9,
            100.0 * gflops / peak,
            plane_peak.precision
        );
        // FeatNet on both views and FeatNetHR on the left one; the stage's time also holds the
        // per-pair matching cost, which is no matrix product
        if let (Some(feat), Some((_, _, binary))) =
            (macs["featnet_per_pixel"].as_f64(), rows.first())
        {
            let hr = macs["featnethr_per_pixel"].as_f64().unwrap_or(0.0);
            let feat_macs = (2.0 * feat + hr) * hp as f64 * wp as f64;
            let feat_gflops = 2.0 * feat_macs / (binary.featnet * 1e-3) / 1e9;
            println!(
                "FeatNet stage: {:.2} GFLOP (both views' features, the guide) in {:.1} ms = {feat_gflops:.0} GFLOP/s, {:.0} % of the {peak:.0} GFLOP/s peak (the time holds the matching cost too)",
                2.0 * feat_macs / 1e9,
                binary.featnet,
                100.0 * feat_gflops / peak,
            );
        }
    }
    drop(service);
    Ok(())
}
