//! The metric names the dashboard, the alert rules and the autoscaler use are exactly ones a
//! running server exports on /metrics.

mod common;

use std::collections::BTreeSet;

use common::*;

fn names_in(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let b = text.as_bytes();
    let mut i = 0;
    while let Some(p) = text[i..].find("bi3d_") {
        let start = i + p;
        let before_ok =
            start == 0 || !(b[start - 1].is_ascii_alphanumeric() || b[start - 1] == b'_');
        let mut end = start;
        while end < b.len()
            && (b[end].is_ascii_lowercase() || b[end].is_ascii_digit() || b[end] == b'_')
        {
            end += 1;
        }
        if before_ok {
            let mut n = &text[start..end];
            for suffix in ["_bucket", "_sum", "_count"] {
                if let Some(s) = n.strip_suffix(suffix) {
                    n = s;
                }
            }
            out.insert(n.to_string());
        }
        i = end.max(start + 1);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deploy_files_only_use_exported_metric_names() {
    let server = Server::start(&[]);
    let m = metrics(&server).await;
    let exported: BTreeSet<String> = m
        .lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|l| l.split_whitespace().next())
        .map(|s| s.to_string())
        .collect();
    assert!(exported.len() >= 20, "{exported:?}");
    let root = repo().join("deploy");
    let files = [
        "grafana/bi3d-dashboard.json",
        "prometheus/bi3d-alerts.yaml",
        "k8s/base/hpa.yaml",
        "k8s/prometheus-adapter-rules.yaml",
        "metric-names.txt",
    ];
    let mut used = BTreeSet::new();
    for f in files {
        let text = std::fs::read_to_string(root.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        let names = names_in(&text);
        for n in &names {
            // a Prometheus series name or a label-free family name the server exports
            assert!(
                exported.contains(n),
                "{f} uses {n}, which the server does not export (it exports {exported:?})"
            );
        }
        used.extend(names);
    }
    // the allow-list is exactly what the server exports
    let listed: BTreeSet<String> = std::fs::read_to_string(root.join("metric-names.txt"))
        .unwrap()
        .lines()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect();
    assert_eq!(
        listed, exported,
        "deploy/metric-names.txt differs from /metrics"
    );
    let names: BTreeSet<String> = bi3d_server::metrics::names::EXPORTED
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(
        names, exported,
        "metrics::names::EXPORTED differs from /metrics"
    );
    println!(
        "{} metric names used by deploy/ files, all exported",
        used.len()
    );
}
