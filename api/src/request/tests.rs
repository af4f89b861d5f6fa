use super::*;

const RULES: PlaneRules = PlaneRules {
    plane_step: 3,
    max_disparity: 192,
    range_multiple: 3,
};
const CAPS: Capabilities = Capabilities {
    binary: Some(RULES),
    continuous: Some(RULES),
    coarser_steps: true,
    paper_cdf: true,
    upscale: Some(UpscaleRule {
        reference_pixels: 290_000,
        max_factor: 3,
    }),
    aggregation: None,
};

fn parse(q: &str) -> Result<DepthRequest, RequestError> {
    let pairs: Vec<(&str, &str)> = q
        .split('&')
        .filter(|s| !s.is_empty())
        .map(|kv| kv.split_once('=').unwrap_or((kv, "")))
        .collect();
    DepthParams::from_pairs(pairs)?.validate(&CAPS)
}

#[test]
fn modes() {
    let r = parse("mode=binary&disparity=31").unwrap();
    assert_eq!(r.plan, PlanePlan::Binary { plane_px: 30 });
    assert_eq!(r.format, OutputFormat::Png);
    let r = parse("mode=quantized&levels=4&format=json").unwrap();
    assert_eq!(
        r.plan,
        PlanePlan::Quantized {
            planes_px: vec![48, 96, 144]
        }
    );
    let r = parse("mode=quantized&planes=10,20,40").unwrap();
    assert_eq!(
        r.plan,
        PlanePlan::Quantized {
            planes_px: vec![9, 21, 39]
        }
    );
    let r = parse("mode=selective&min=17&max=61&format=labels").unwrap();
    assert_eq!(
        r.plan,
        PlanePlan::Selective(PlaneRange {
            d_min_px: 15,
            d_max_px: 63,
            step_px: 3
        })
    );
    let r = parse("mode=full&format=npy&timeout_ms=500").unwrap();
    assert_eq!(
        r.plan,
        PlanePlan::Full(PlaneRange {
            d_min_px: 0,
            d_max_px: 192,
            step_px: 3
        })
    );
    assert_eq!(r.timeout_ms, Some(500));
    assert_eq!(r.budget_ms, None);
    let r = parse("mode=quantized&levels=8&budget_ms=99.5").unwrap();
    assert_eq!(r.budget_ms, Some(99.5));
}

#[test]
fn metres() {
    // f·B = 720 * 0.5 = 360 px·m: 10 m is 36 px
    let r = parse("mode=binary&depth_m=10&focal_px=720&baseline_m=0.5").unwrap();
    assert_eq!(r.plan, PlanePlan::Binary { plane_px: 36 });
    let r =
        parse("mode=selective&min_depth_m=5&max_depth_m=20&focal_px=720&baseline_m=0.5").unwrap();
    assert_eq!(
        r.plan,
        PlanePlan::Selective(PlaneRange {
            d_min_px: 18,
            d_max_px: 72,
            step_px: 3
        })
    );
    let r = parse("mode=quantized&depths_m=20,5,10&focal_px=720&baseline_m=0.5").unwrap();
    assert_eq!(
        r.plan,
        PlanePlan::Quantized {
            planes_px: vec![18, 36, 72]
        }
    );
    assert_eq!(parse("mode=quantized&levels=4").unwrap().cdf, Cdf::Monotone);
    assert_eq!(
        parse("mode=quantized&levels=4&cdf=paper").unwrap().cdf,
        Cdf::Paper
    );
    let e = parse("mode=quantized&levels=4&cdf=cummax").unwrap_err();
    assert_eq!(e.code(), "bad_parameter");
    assert!(e.to_string().contains("monotone or paper"), "{e}");
    // binary (one plane) has no curve to read: there it would be silently meaningless
    assert_eq!(
        parse("mode=binary&disparity=9&cdf=paper")
            .unwrap_err()
            .code(),
        "bad_parameter"
    );
    let e = parse("mode=binary&depth_m=10").unwrap_err();
    assert_eq!(e.code(), "bad_calibration");
    assert!(e.to_string().contains("focal_px and baseline_m"));
    let e = parse("mode=binary&depth_m=1&focal_px=720&baseline_m=0.5").unwrap_err();
    assert!(
        e.to_string().contains("closest testable depth is 1.875 m"),
        "{e}"
    );
    assert_eq!(
        parse("mode=binary&depth_m=1&focal_px=720")
            .unwrap_err()
            .code(),
        "missing_parameter"
    );
}

#[test]
fn bad_requests_say_what_to_fix() {
    let cases = [
        ("", "missing_parameter"),
        ("mode=fast", "unknown_mode"),
        ("mode=binary", "missing_parameter"),
        ("mode=binary&disparity=abc", "bad_parameter"),
        ("mode=binary&disparity=500", "bad_planes"),
        (
            "mode=binary&disparity=10&depth_m=3",
            "conflicting_parameters",
        ),
        (
            "mode=binary&disparity=10&format=labels",
            "format_not_for_mode",
        ),
        ("mode=binary&disparity=10&format=tiff", "unknown_format"),
        ("mode=binary&disparity=10&levels=4", "bad_parameter"),
        ("mode=binary&disparity=10&disparity=12", "bad_parameter"),
        ("mode=binary&dispariti=10", "unknown_parameter"),
        ("mode=quantized&levels=1", "bad_planes"),
        ("mode=quantized&levels=65", "bad_planes"),
        (
            "mode=quantized&levels=4&planes=10",
            "conflicting_parameters",
        ),
        ("mode=quantized&planes=30,20", "bad_planes"),
        ("mode=quantized&planes=", "bad_parameter"),
        ("mode=quantized&planes=,9,,12,", "bad_parameter"),
        ("mode=quantized&planes=9,12,", "bad_parameter"),
        ("mode=quantized&planes=9, ,12", "bad_parameter"),
        (
            "mode=quantized&depths_m=5,,2&focal_px=720&baseline_m=0.5",
            "bad_parameter",
        ),
        (
            "mode=binary&depth_m=10&focal_px=1e-300&baseline_m=0.5",
            "bad_calibration",
        ),
        ("mode=selective&min=40&max=40", "bad_planes"),
        ("mode=selective&min=40", "missing_parameter"),
        ("mode=full&min=3", "bad_parameter"),
        ("mode=full&timeout_ms=0", "bad_parameter"),
        ("mode=full&budget_ms=0", "bad_parameter"),
        ("mode=full&budget_ms=-20", "bad_parameter"),
        ("mode=full&budget_ms=NaN", "bad_parameter"),
        ("mode=full&budget_ms=inf", "bad_parameter"),
        ("mode=full&budget_ms=1e9", "bad_parameter"),
        ("mode=full&budget_ms=soon", "bad_parameter"),
    ];
    for (q, code) in cases {
        let e = parse(q).expect_err(q);
        assert_eq!(e.code(), code, "{q}: {e}");
    }
    assert_eq!(
        parse("mode=quantized&levels=1").unwrap_err().to_string(),
        "levels must be between 2 and 64, got 1"
    );
    // a computed number in a message has a fixed precision, whatever the input made of it
    let e = parse("mode=binary&depth_m=1e-300&focal_px=720&baseline_m=0.5").unwrap_err();
    let m = e.to_string();
    assert!(m.len() < 200 && m.contains("3.600e302 px"), "{m}");
}

#[test]
fn capabilities_limit_modes() {
    let caps = Capabilities {
        continuous: None,
        ..CAPS
    };
    let e = DepthParams {
        mode: Some("full".into()),
        ..Default::default()
    }
    .validate(&caps)
    .unwrap_err();
    assert_eq!(e.code(), "mode_not_supported");
    assert!(e.to_string().contains("binary, quantized"));
}

#[test]
fn upscale_is_for_the_binary_head_and_checked_against_its_rule() {
    assert_eq!(
        parse("mode=binary&disparity=9").unwrap().upscale,
        Upscale::Off
    );
    assert_eq!(
        parse("mode=binary&disparity=9&upscale=auto")
            .unwrap()
            .upscale,
        Upscale::Auto
    );
    assert_eq!(
        parse("mode=quantized&planes=6,12&upscale=3")
            .unwrap()
            .upscale,
        Upscale::Factor(3)
    );
    for (q, code) in [
        ("mode=selective&min=4&max=20&upscale=2", "bad_parameter"),
        ("mode=full&upscale=auto", "bad_parameter"),
        ("mode=binary&disparity=9&upscale=4", "bad_upscale"),
        ("mode=binary&disparity=99&upscale=2", "bad_upscale"),
        ("mode=binary&disparity=9&upscale=0", "bad_parameter"),
    ] {
        assert_eq!(parse(q).unwrap_err().code(), code, "{q}");
    }
    // a model without a rule: only the input's size
    let caps = Capabilities {
        upscale: None,
        ..CAPS
    };
    let pairs = [("mode", "binary"), ("disparity", "9"), ("upscale", "2")];
    let e = DepthParams::from_pairs(pairs)
        .unwrap()
        .validate(&caps)
        .unwrap_err();
    assert!(e.to_string().contains("no upscale rule"), "{e}");
}

#[test]
fn the_head_is_the_bundles_default_or_the_one_asked() {
    use crate::aggregate::{Fill, SgmParams};
    let agg = Aggregation {
        params: SgmParams {
            p1: 0.5,
            p2: 4.0,
            paths: 8,
            tau: 0.0,
            scale: 32,
            max_cost: 9.0,
            uniqueness: 0,
            lr_max_diff: 0.0,
            fill: Fill::Auc,
        },
        default_quantized: false,
        default_continuous: true,
    };
    let caps = Capabilities {
        aggregation: Some(agg),
        ..CAPS
    };
    let p = |q: &str, caps: &Capabilities| {
        let pairs: Vec<(&str, &str)> = q.split('&').filter_map(|kv| kv.split_once('=')).collect();
        DepthParams::from_pairs(pairs).unwrap().validate(caps)
    };
    assert_eq!(p("mode=full", &caps).unwrap().head, DepthHead::Sgm);
    assert_eq!(
        p("mode=full&head=regnet", &caps).unwrap().head,
        DepthHead::Regnet
    );
    assert_eq!(
        p("mode=selective&min=3&max=30", &caps).unwrap().head,
        DepthHead::Sgm
    );
    // the paper's reading is the learned head's
    assert_eq!(
        p("mode=full&cdf=paper", &caps).unwrap().head,
        DepthHead::Regnet
    );
    assert_eq!(
        p("mode=full&cdf=paper&head=sgm", &caps).unwrap_err().code(),
        "conflicting_parameters"
    );
    assert_eq!(
        p("mode=quantized&levels=4", &caps).unwrap().head,
        DepthHead::Argmax
    );
    assert_eq!(
        p("mode=quantized&levels=4&head=sgm", &caps).unwrap().head,
        DepthHead::Sgm
    );
    for q in [
        "mode=quantized&levels=4&head=regnet",
        "mode=full&head=argmax",
        "mode=full&head=x",
    ] {
        assert_eq!(p(q, &caps).unwrap_err().code(), "bad_parameter", "{q}");
    }
    let e = p("mode=binary&disparity=9&head=sgm", &caps).unwrap_err();
    assert!(e.to_string().contains("absent for this mode"), "{e}");
    // without an aggregated head: the learned one, and sgm refused with the reason
    assert_eq!(p("mode=full", &CAPS).unwrap().head, DepthHead::Regnet);
    let e = p("mode=full&head=sgm", &CAPS).unwrap_err();
    assert!(e.to_string().contains("no aggregated head"), "{e}");
}

#[test]
fn paper_cdf_needs_the_paper_graph() {
    let caps = Capabilities {
        paper_cdf: false,
        ..CAPS
    };
    let p = |q: &str| {
        let pairs: Vec<(&str, &str)> = q.split('&').filter_map(|kv| kv.split_once('=')).collect();
        DepthParams::from_pairs(pairs).unwrap().validate(&caps)
    };
    let e = p("mode=full&cdf=paper").unwrap_err();
    assert_eq!(e.code(), "bad_parameter");
    assert!(e.to_string().contains("no paper graph"), "{e}");
    // quantized reads the binary head, which always has the paper's bins
    assert!(p("mode=quantized&levels=4&cdf=paper").is_ok());
    assert!(p("mode=full").is_ok());
}

#[test]
fn every_mode_offers_json_and_the_table_decides_validation() {
    for m in Mode::ALL {
        assert!(m.formats().contains(&OutputFormat::Json));
        for f in OutputFormat::ALL {
            assert_eq!(m.encoding(f).is_some(), m.formats().contains(&f));
        }
    }
    assert_eq!(Mode::Binary.encoding(OutputFormat::Labels), None);
    assert_eq!(
        Mode::Selective.encoding(OutputFormat::Labels),
        Some(Encoding::Labels)
    );
}
