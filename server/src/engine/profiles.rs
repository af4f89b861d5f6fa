//! TensorRT optimisation profiles. Every graph of a bundle has dynamic axes (pairs, planes, image
//! size); without profiles TensorRT builds one from the first tensors it sees and rebuilds an engine
//! (minutes) whenever a request falls outside it. Here each dynamic input gets the smallest, the
//! typical and the largest shape the server will ever run — derived from the manifest's symbolic
//! shapes and the configured batch and size limits — so every engine is built once, when its session
//! is created, and serving never builds one.
//!
//! The manifest's symbols: `R` pairs (FeatNet, the pair cost, SegNet's features) or requests
//! (RegNet), `P` planes of a SegNet batch, `N` planes of one continuous-head run, `H`×`W` the padded
//! input, `h`×`w` the features (`H`/stride), `w_canvas` SegNet's canvas (`w` + the canvas kernel's
//! `max_shift`). A symbol the server does not know is an error naming it.

use super::bundle::GraphSpec;

/// What bounds the shapes the server runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeLimits {
    pub featnet_max_batch: u32,
    pub segnet_max_batch: u32,
    pub regnet_max_batch: u32,
    /// Most planes one continuous-head run takes (the full range at the head's step).
    pub max_range_planes: u32,
    pub feature_stride: u32,
    /// Padded input sizes, (height, width): the smallest the bundle takes, the one to optimise for
    /// (the first warm-up size), the largest served (`--trt-max-size`).
    pub min_size: (u32, u32),
    pub opt_size: (u32, u32),
    pub max_size: (u32, u32),
}

/// One graph's profile in ONNX Runtime's option syntax (`name:1x3x96x96,other:…`); empty strings
/// for a graph without dynamic inputs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Profile {
    pub min: String,
    pub opt: String,
    pub max: String,
}

impl Profile {
    pub fn is_empty(&self) -> bool {
        self.min.is_empty()
    }

    /// A short stable key of the profile (FNV-1a), for engine cache file names: engines built for
    /// other limits never overwrite these.
    pub fn key(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in [&self.min, &self.opt, &self.max]
            .iter()
            .flat_map(|s| s.bytes().chain([b'|']))
        {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        format!("{h:016x}")
    }
}

#[derive(Debug, Clone, Copy)]
enum Corner {
    Min,
    Opt,
    Max,
}

fn dim(symbol: &str, stage: &str, corner: Corner, l: &ShapeLimits) -> Result<u32, String> {
    let pick = |min: u32, opt: u32, max: u32| match corner {
        Corner::Min => min,
        Corner::Opt => opt,
        Corner::Max => max,
    };
    let size = match corner {
        Corner::Min => l.min_size,
        Corner::Opt => l.opt_size,
        Corner::Max => l.max_size,
    };
    let stride = l.feature_stride.max(1);
    Ok(match symbol {
        "R" => match stage {
            "featnet" => pick(1, 1, l.featnet_max_batch),
            // each plane of a SegNet batch may come from another pair
            "segnet" | "segrefine" => pick(1, 1, l.segnet_max_batch),
            "regnet" => pick(1, 1, l.regnet_max_batch),
            other => return Err(format!("stage {other:?} has no batch of pairs")),
        },
        "P" => pick(1, l.segnet_max_batch, l.segnet_max_batch),
        "N" => pick(1, l.max_range_planes, l.max_range_planes),
        "H" => size.0,
        "W" => size.1,
        "h" => size.0 / stride,
        "w" => size.1 / stride,
        other => return Err(format!("unknown dimension {other:?}")),
    })
}

/// The profile of `graph` under `limits`.
pub fn profile(graph: &GraphSpec, limits: &ShapeLimits) -> Result<Profile, String> {
    let corner = |c: Corner| -> Result<String, String> {
        let mut parts = Vec::new();
        for input in &graph.inputs {
            if input.is_static() {
                continue; // static: TensorRT needs no profile for it
            }
            let dims = input
                .dims(|s| match s {
                    // SegNet's canvas: the features and max_shift more columns (its kernel's entry)
                    "w_canvas" => {
                        let extra = graph.kernel.as_ref().and_then(|k| k.max_shift);
                        let extra = extra.and_then(|m| u32::try_from(m).ok()).ok_or_else(|| {
                            "dimension \"w_canvas\" needs the graph's kernel max_shift".to_string()
                        })?;
                        dim("w", &graph.stage, c, limits).map(|w| u64::from(w + extra))
                    }
                    s => dim(s, &graph.stage, c, limits).map(u64::from),
                })
                .map_err(|e| format!("graph {} input {}: {e}", graph.file, input.name))?;
            let dims: Vec<String> = dims.iter().map(u64::to_string).collect();
            parts.push(format!("{}:{}", input.name, dims.join("x")));
        }
        Ok(parts.join(","))
    };
    Ok(Profile {
        min: corner(Corner::Min)?,
        opt: corner(Corner::Opt)?,
        max: corner(Corner::Max)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::bundle::Bundle;

    fn limits() -> ShapeLimits {
        ShapeLimits {
            featnet_max_batch: 4,
            segnet_max_batch: 8,
            regnet_max_batch: 2,
            max_range_planes: 65,
            feature_stride: 3,
            min_size: (96, 96),
            opt_size: (384, 672),
            max_size: (1152, 1920),
        }
    }

    fn shipped() -> Bundle {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/bi3d-small-synth");
        Bundle::load(&dir).expect("the shipped bundle loads")
    }

    #[test]
    fn every_graph_of_the_shipped_bundle_gets_a_profile_from_its_manifest() {
        let b = shipped();
        let m = &b.manifest;
        let l = ShapeLimits {
            feature_stride: m.feature_stride,
            ..limits()
        };
        for (name, g) in &m.graphs {
            let p = profile(g, &l).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!p.is_empty(), "{name}");
            // one entry per input, in the manifest's order
            let names: Vec<&str> = p
                .max
                .split(',')
                .map(|s| s.split(':').next().unwrap())
                .collect();
            let want: Vec<&str> = g.inputs.iter().map(|t| t.name.as_str()).collect();
            assert_eq!(names, want, "{name}");
        }
        let s = m.feature_stride;
        let fc = m.feature_channels;
        let featnet = profile(&m.graphs["featnet"], &l).unwrap();
        assert_eq!(featnet.min, "left:1x3x96x96,right:1x3x96x96");
        assert_eq!(featnet.opt, "left:1x3x384x672,right:1x3x384x672");
        assert_eq!(featnet.max, "left:4x3x1152x1920,right:4x3x1152x1920");
        let segnet = profile(&m.graphs["segnet"], &l).unwrap();
        let feat = |r: u32, h: u32, w: u32| format!("{r}x{fc}x{}x{}", h / s, w / s);
        assert!(
            segnet.max.starts_with(&format!(
                "left_features:{},right_features:{},plane_request:8,plane_shift:8",
                feat(8, 1152, 1920),
                feat(8, 1152, 1920)
            )),
            "{}",
            segnet.max
        );
        assert!(segnet.min.contains("plane_request:1,plane_shift:1"));
        assert!(segnet.opt.contains("plane_request:8,") && segnet.opt.contains(&feat(1, 384, 672)));
        // the canvas: the features' width and the kernel's max_shift more columns
        let canvas = profile(&m.graphs["segnet_canvas"], &l).unwrap();
        let cin = m.graphs["segnet_canvas"].inputs[0].shape[1]
            .as_u64()
            .unwrap();
        assert!(
            canvas
                .max
                .starts_with(&format!("canvas:8x{cin}x{}x{}", 1152 / s, 1920 / s + 64)),
            "{}",
            canvas.max
        );
        let regnet = profile(&m.graphs["regnet"], &l).unwrap();
        assert!(
            regnet
                .max
                .starts_with(&format!("logits:2x65x{}x{}", 1152 / s, 1920 / s)),
            "{}",
            regnet.max
        );
        assert!(regnet.max.ends_with("d_min:2,d_step:2"), "{}", regnet.max);
        assert!(regnet
            .min
            .starts_with(&format!("logits:1x1x{}x{}", 96 / s, 96 / s)));
    }

    #[test]
    fn static_inputs_are_left_out_and_unknown_symbols_are_named() {
        let g: GraphSpec = serde_json::from_value(serde_json::json!({
            "file": "x.onnx", "stage": "segnet",
            "inputs": [
                {"name": "fixed", "dtype": "float32", "shape": [1, 3, 8, 8]},
                {"name": "planes", "dtype": "int64", "shape": ["P"]}
            ],
            "outputs": []
        }))
        .unwrap();
        let p = profile(&g, &limits()).unwrap();
        assert_eq!(
            (p.min.as_str(), p.opt.as_str(), p.max.as_str()),
            ("planes:1", "planes:8", "planes:8")
        );
        let mut bad = g.clone();
        bad.inputs[1].shape = vec![serde_json::json!("Q")];
        let e = profile(&bad, &limits()).unwrap_err();
        assert!(
            e.contains("x.onnx") && e.contains("planes") && e.contains("\"Q\""),
            "{e}"
        );
        let mut bad = g;
        bad.stage = "mystery".into();
        bad.inputs[1].shape = vec![serde_json::json!("R")];
        assert!(profile(&bad, &limits()).unwrap_err().contains("mystery"));
    }

    #[test]
    fn the_cache_key_follows_the_profile() {
        let g = &shipped().manifest.graphs["featnet"];
        let a = profile(g, &limits()).unwrap();
        let b = profile(
            g,
            &ShapeLimits {
                max_size: (1152, 2016),
                ..limits()
            },
        )
        .unwrap();
        assert_eq!(a.key(), profile(g, &limits()).unwrap().key());
        assert_ne!(a.key(), b.key());
        assert_eq!(a.key().len(), 16);
    }
}
