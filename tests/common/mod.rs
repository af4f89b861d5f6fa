//! Test harness: the real `bi3d-server` binary on loopback, the real bundle, real clients.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// Dev pair `name` (tests/data), or the pair in folder `name` when it is an absolute path.
pub fn dev_pair(name: &str) -> (PathBuf, PathBuf) {
    let d = repo().join("tests/data").join(name);
    assert!(
        d.join("left.png").exists(),
        "dev pair {} is missing (tests/data)",
        d.display()
    );
    (d.join("left.png"), d.join("right.png"))
}

pub fn dev_gt(name: &str) -> (Vec<f32>, usize, usize) {
    read_npy(&std::fs::read(repo().join("tests/data").join(name).join("disp.npy")).unwrap())
}

pub fn model_dir() -> PathBuf {
    std::env::var_os("BI3D_TEST_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("models/bi3d-small-synth"))
}

pub fn ort_lib() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return PathBuf::from(p);
    }
    let p = repo().join(".cache/onnxruntime/libonnxruntime.so.1.31.1");
    assert!(
        p.exists(),
        "ONNX Runtime not found: run `make ort` or set ORT_DYLIB_PATH"
    );
    p
}

/// A running server; SIGTERM then kill on drop.
pub struct Server {
    pub child: Child,
    pub http: String,
    pub grpc: String,
    pub stderr_log: PathBuf,
}

/// This test process's calibration cache: shared by its servers, never by another run's (a rebuilt
/// binary is another key anyway).
pub fn calibration_dir() -> PathBuf {
    std::env::temp_dir().join(format!("bi3d-test-calibration-{}", std::process::id()))
}

impl Server {
    pub fn start(extra: &[&str]) -> Server {
        Server::start_env(extra, &[])
    }

    /// Like `start`, with extra environment variables for the server process.
    pub fn start_env(extra: &[&str], env: &[(&str, &str)]) -> Server {
        let log = std::env::temp_dir().join(format!(
            "bi3d-test-{}-{}.log",
            std::process::id(),
            rand_suffix()
        ));
        let err = std::fs::File::create(&log).unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_bi3d-server"));
        cmd.args([
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
            "--warmup",
            "288x384",
            "--intra-threads",
            "2",
        ])
        .arg("--model")
        .arg(model_dir())
        .args(extra)
        .env("ORT_DYLIB_PATH", ort_lib())
        // 288x384 is a size `upscale=auto` upsamples: its 2x warm-up (on by default) only where a
        // test asks for it (`--warmup-upscale true`), so every other server starts sooner
        .env("BI3D_WARMUP_UPSCALE", "false")
        // a test binary's servers with the same work settings calibrate once and share the points
        // (`--calibration-cache`; tests/budget.rs checks the reuse itself)
        .env("BI3D_CALIBRATION_CACHE", calibration_dir())
        .env(
            "BI3D_LOG",
            std::env::var("BI3D_TEST_LOG").unwrap_or_else(|_| "info,ort=warn".into()),
        )
        .envs(env.iter().copied())
        .stdout(Stdio::piped())
        .stderr(err);
        let mut child = cmd.spawn().expect("starting bi3d-server");
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let (mut http, mut grpc) = (String::new(), String::new());
        for line in lines.by_ref() {
            let line = line.unwrap();
            if let Some(rest) = line.strip_prefix("bi3d-server listening ") {
                for kv in rest.split_whitespace() {
                    if let Some(v) = kv.strip_prefix("http=") {
                        http = format!("http://{v}");
                    }
                    if let Some(v) = kv.strip_prefix("grpc=") {
                        grpc = format!("http://{v}");
                    }
                }
                break;
            }
        }
        std::thread::spawn(move || for _ in lines {});
        assert!(
            !http.is_empty(),
            "the server did not start; see {}",
            log.display()
        );
        let s = Server {
            child,
            http,
            grpc,
            stderr_log: log,
        };
        s.wait_ready(Duration::from_secs(180));
        s
    }

    pub fn wait_ready(&self, timeout: Duration) {
        let t = Instant::now();
        loop {
            if let Ok(200) = http_status(&format!("{}/readyz", self.http)) {
                return;
            }
            assert!(
                t.elapsed() < timeout,
                "server not ready after {timeout:?}; log: {}",
                std::fs::read_to_string(&self.stderr_log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn rss_kb(&self) -> u64 {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).unwrap_or_default();
        s.lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or(0)
    }

    /// The server's peak resident memory so far (VmHWM), kB.
    pub fn peak_rss_kb(&self) -> u64 {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).unwrap_or_default();
        s.lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or(0)
    }

    pub fn terminate(&mut self) {
        unsafe_kill(self.child.id(), 15);
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.stderr_log).unwrap_or_default()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        unsafe_kill(self.child.id(), 15);
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(10) {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn unsafe_kill(pid: u32, sig: i32) {
    let _ = Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(pid.to_string())
        .status();
}

fn rand_suffix() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(Instant::now().elapsed().as_nanos());
    h.finish() % 1_000_000
}

/// HTTP/1.0 GET over a plain socket (no async runtime needed); returns the status code.
pub fn http_status(url: &str) -> std::io::Result<u16> {
    use std::io::{Read, Write};
    let rest = url.strip_prefix("http://").unwrap_or(url);
    let (host, path) = rest
        .split_once('/')
        .map(|(h, p)| (h, format!("/{p}")))
        .unwrap_or((rest, "/".into()));
    let mut s = std::net::TcpStream::connect(host)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {host}\r\n\r\n")?;
    let mut buf = String::new();
    s.read_to_string(&mut buf)?;
    buf.split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or(std::io::ErrorKind::InvalidData.into())
}

/// Reads a little-endian float32 (or uint8) `.npy` into f32 values, with its 2-D shape.
pub fn read_npy(b: &[u8]) -> (Vec<f32>, usize, usize) {
    assert_eq!(&b[..6], b"\x93NUMPY", "not an npy file");
    let (hl, start) = if b[6] == 1 {
        (u16::from_le_bytes([b[8], b[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
    };
    let header = std::str::from_utf8(&b[start..start + hl]).unwrap();
    let shape = header
        .split("'shape': (")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap();
    let dims: Vec<usize> = shape
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let data = &b[start + hl..];
    let v: Vec<f32> = if header.contains("'<f4'") {
        data.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else if header.contains("'|u1'") {
        data.iter().map(|&x| x as f32).collect()
    } else {
        panic!("unsupported npy dtype: {header}")
    };
    (v, dims[0], dims[1])
}

/// The model environment's Python (`BI3D_PYTHON`, else `make model-env`'s `model/.venv`).
pub fn model_python() -> String {
    std::env::var("BI3D_PYTHON")
        .unwrap_or_else(|_| repo().join("model/.venv/bin/python").display().to_string())
}

/// The Python reference pipeline (`python -m bi3d_model infer`) on the same bundle and inputs.
pub fn python_infer(left: &Path, right: &Path, args: &[&str]) -> Vec<f32> {
    let python = model_python();
    assert!(Path::new(&python).exists(), "the reference pipeline needs the model environment: run `make model-env` (or set BI3D_PYTHON)");
    let out = std::env::temp_dir().join(format!(
        "bi3d-ref-{}-{}.npy",
        std::process::id(),
        rand_suffix()
    ));
    let status = Command::new(&python)
        .current_dir(repo().join("model"))
        .args(["-m", "bi3d_model", "infer", "--bundle"])
        .arg(model_dir())
        .arg("--left")
        .arg(left)
        .arg("--right")
        .arg(right)
        .args(args)
        .arg("--out")
        .arg(&out)
        .arg("--threads")
        .arg("2")
        .stdout(Stdio::null())
        .status()
        .expect("running the Python reference");
    assert!(status.success(), "reference infer failed for {args:?}");
    let v = read_npy(&std::fs::read(&out).unwrap()).0;
    let _ = std::fs::remove_file(out);
    v
}

/// EPE and D1 (%) of a disparity map against ground truth (NaN: none) in [0, max], as the
/// evaluation computes them: a missing prediction counts as an error of `max`.
pub fn epe_d1(pred: &[f32], gt: &[f32], max: f32) -> (f64, f64) {
    let (mut n, mut epe, mut d1) = (0usize, 0f64, 0usize);
    for (&p, &g) in pred.iter().zip(gt) {
        if !(g.is_finite() && (0.0..=max).contains(&g)) {
            continue;
        }
        n += 1;
        let e = if p.is_finite() { (p - g).abs() } else { max };
        epe += e as f64;
        d1 += usize::from(e > 3.0 && e > 0.05 * g);
    }
    (epe / n as f64, 100.0 * d1 as f64 / n as f64)
}

/// Mean of |a - b| over two answers of the same size.
pub fn mean_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() as f64)
        .sum::<f64>()
        / a.len() as f64
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            if x.is_nan() && y.is_nan() {
                0.0
            } else if x.is_nan() || y.is_nan() {
                f32::INFINITY
            } else {
                (x - y).abs()
            }
        })
        .fold(0.0, f32::max)
}

/// The server's /metrics text.
pub async fn metrics(server: &Server) -> String {
    reqwest::get(format!("{}/metrics", server.http))
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

/// The value of a Prometheus series (sum over series matching all `labels`) from /metrics text.
pub fn metric(text: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter(|l| {
            l.starts_with(name)
                && (l[name.len()..].starts_with('{') || l[name.len()..].starts_with(' '))
        })
        .filter(|l| {
            labels
                .iter()
                .all(|(k, v)| l.contains(&format!("{k}=\"{v}\"")))
        })
        .filter_map(|l| l.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()))
        .sum()
}

/// A multipart upload of two image files as `left` and `right`.
pub fn upload_form(left: &Path, right: &Path) -> reqwest::multipart::Form {
    use reqwest::multipart::{Form, Part};
    Form::new()
        .part(
            "left",
            Part::bytes(std::fs::read(left).unwrap()).file_name("l.png"),
        )
        .part(
            "right",
            Part::bytes(std::fs::read(right).unwrap()).file_name("r.png"),
        )
}

/// A multipart upload of dev pair `pair`'s left and right PNGs.
pub fn pair_form(pair: &str) -> reqwest::multipart::Form {
    let (l, r) = dev_pair(pair);
    upload_form(&l, &r)
}

/// Server flags that make concurrent requests share runs: a generous batch window, SegNet batches of
/// up to 16 planes, FeatNet batches of up to 4 pairs.
pub const BATCH_WINDOW: [&str; 6] = [
    "--max-batch-wait-us",
    "40000",
    "--segnet-max-batch",
    "16",
    "--featnet-max-batch",
    "4",
];

/// Every query once alone, then `clients` at once (query `i % n` each): each concurrent answer
/// must equal its solo answer within 1e-4. Returns the stages' batches of more than one item during
/// the burst, (segnet, featnet).
pub async fn burst_matches_solo(
    server: &Server,
    queries: &[(&'static str, &'static str)],
    clients: usize,
) -> (f64, f64) {
    let mut solo = Vec::new();
    for (q, p) in queries {
        let (l, r) = dev_pair(p);
        solo.push(depth_npy(server, q, &l, &r).await);
    }
    let over_one = |m: &str, stage: &str| {
        metric(m, "bi3d_batch_size_count", &[("stage", stage)])
            - metric(
                m,
                "bi3d_batch_size_bucket",
                &[("stage", stage), ("le", "1.0")],
            )
    };
    let before = metrics(server).await;
    let mut tasks = Vec::new();
    for i in 0..clients {
        let (q, p) = queries[i % queries.len()];
        let url = format!("{}/depth?{q}&format=npy", server.http);
        tasks.push(tokio::spawn(async move {
            let r = reqwest::Client::new()
                .post(url)
                .multipart(pair_form(p))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200);
            (i, read_npy(&r.bytes().await.unwrap()).0)
        }));
    }
    for t in tasks {
        let (i, got) = t.await.unwrap();
        let d = max_abs_diff(&got, &solo[i % queries.len()]);
        assert!(
            d <= 1e-4,
            "client {i} ({}): batched result differs from its solo result by {d}",
            queries[i % queries.len()].0
        );
    }
    let after = metrics(server).await;
    let seg = over_one(&after, "segnet") - over_one(&before, "segnet");
    let feat = over_one(&after, "featnet") - over_one(&before, "featnet");
    println!("batches larger than one during the burst: segnet {seg}, featnet {feat}");
    (seg, feat)
}

/// GET `url` as JSON.
pub async fn get_json(url: &str) -> serde_json::Value {
    reqwest::get(url).await.unwrap().json().await.unwrap()
}

/// POST /depth with `query&format=npy` and a pair of image files; asserts 200 and returns the array.
pub async fn depth_npy(server: &Server, query: &str, left: &Path, right: &Path) -> Vec<f32> {
    let form = upload_form(left, right);
    let r = reqwest::Client::new()
        .post(format!("{}/depth?{query}&format=npy", server.http))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200, "{query}");
    read_npy(&r.bytes().await.unwrap()).0
}

/// Runs the server on the shipped bundle with `args` until it exits, which it must do with a failure
/// (a start-up it has to refuse); returns what it wrote to stderr. `ORT_DYLIB_PATH` is the CPU
/// library unless `args` say otherwise.
pub fn start_up_error(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_bi3d-server"))
        .args(["--http-addr", "127.0.0.1:0", "--grpc-addr", "off"])
        .args(args)
        .arg("--model")
        .arg(model_dir())
        .env("ORT_DYLIB_PATH", ort_lib())
        .output()
        .unwrap();
    assert!(!out.status.success(), "the server started with {args:?}");
    String::from_utf8_lossy(&out.stderr).into_owned()
}
