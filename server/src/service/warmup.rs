//! Warm-up before readiness: every head at each warm-up size with every stage at its largest batch
//! (the first client pays no first-run cost and ONNX Runtime's arena reaches its working size), then
//! the first points of the latency budget's cost model and of the host-memory model (each
//! calibration run runs alone and is measured; `--calibration-cache` keeps them for a later start),
//! and the idle resident set the host-memory budget counts from.

use std::time::{Duration, Instant};

use bi3d_api::DepthParams;

use super::calibration::{CalibrationCache, Miss};
use super::{Output, Pair, Service, Work};
use crate::codec::decode::RgbImage;
use crate::engine::BatchConfig;

impl Service {
    /// Runs every head at each warm-up size before the server reports ready, with every stage at its
    /// largest batch: the first client does not pay for ONNX Runtime's (or TensorRT's) first-run cost,
    /// and ONNX Runtime's memory arena reaches its working size before ready, so the server's memory
    /// stays flat under load afterwards (the arena grows in doublings, so a first large batch in the
    /// middle of serving would show as a step of hundreds of MB). Outside admission and the request
    /// metrics. With `upscale` (`--warmup-upscale`), a size `upscale=auto` would upsample is warmed
    /// up at that factor too (binary head only).
    pub async fn warm_up(
        &self,
        sizes: &[(u32, u32)],
        upscale: bool,
        batching: &BatchConfig,
        cache: Option<&CalibrationCache>,
    ) -> anyhow::Result<()> {
        let sizes = self.warm_up_sizes(sizes, upscale);
        for &((h, w), upscaled) in &sizes {
            let img = RgbImage {
                width: w,
                height: h,
                pixels: vec![0.5; (w * h * 3) as usize],
            };
            let mut queries = Vec::new();
            if let Some(rules) = self.capabilities.binary {
                // FeatNet's largest batch of pairs, carrying together SegNet's largest batch of planes
                let pairs = batching.featnet_max_batch;
                let planes = batching.segnet_max_batch.div_ceil(pairs) as u32;
                let levels = (planes + 1).clamp(2, rules.max_levels());
                queries.extend((0..pairs).map(|_| DepthParams {
                    mode: Some("quantized".into()),
                    levels: Some(levels),
                    ..Default::default()
                }));
            }
            if let Some(rules) = self.capabilities.continuous.filter(|_| !upscaled) {
                // the smallest legal range: exercises SegNet logits and the continuous head at this size
                queries.extend((0..batching.regnet_max_batch).map(|_| DepthParams {
                    mode: Some("selective".into()),
                    min: Some(0.0),
                    max: Some(rules.range_multiple as f64),
                    ..Default::default()
                }));
            }
            // counted as admitted, so that the stages batch them as they would requests
            let run = |q: DepthParams| {
                let img = img.clone();
                let entered = self.engine.admitted.enter();
                async move {
                    let _entered = entered;
                    let work = Work::Depth(self.validate(&q)?);
                    let pair = Pair {
                        left: img.clone(),
                        right: img,
                        decode: Duration::ZERO,
                    };
                    self.execute(&work, pair, Output::Arrays, None, Instant::now())
                        .await
                        .map_err(|e| anyhow::anyhow!("warm-up {h}x{w} {q:?}: {e}"))?;
                    anyhow::Ok(())
                }
            };
            let t = Instant::now();
            let n = queries.len();
            for r in futures::future::join_all(queries.into_iter().map(run)).await {
                r?;
            }
            tracing::info!(size = %format!("{h}x{w}"), requests = n, ms = t.elapsed().as_millis() as u64, "warmed up at the largest batches");
        }
        let calibration = match cache {
            Some(cache) => self.calibrate_or_reuse(&sizes, cache).await?,
            None => {
                self.calibrate(&sizes).await?;
                "measured".to_string()
            }
        };
        let _ = self.calibration.set(calibration);
        // the idle server, warmed up and trimmed: what the host-memory budget leaves for requests
        self.host.open()
    }

    /// The warm-up sizes, then (marked true) the size `upscale=auto` runs each at, where the bundle's
    /// rule upsamples it and the upsampled pair fits the input limits: a pair upsampled S
    /// times has the same network inputs as a request at that factor, so the first such request pays
    /// no first-run cost and the latency budget knows its cost.
    fn warm_up_sizes(&self, sizes: &[(u32, u32)], upscale: bool) -> Vec<((u32, u32), bool)> {
        let mut out: Vec<((u32, u32), bool)> = sizes.iter().map(|&s| (s, false)).collect();
        let rule = self.capabilities.upscale;
        let Some(rule) = rule.filter(|_| upscale && self.capabilities.binary.is_some()) else {
            return out;
        };
        for &(h, w) in sizes {
            let s = rule.auto_factor(h, w);
            let up = (h * s, w * s);
            if s > 1
                && self.size_limit.check("--warmup", up.1, up.0).is_ok()
                && !out.iter().any(|(size, _)| *size == up)
            {
                out.push((up, true));
            }
        }
        out
    }

    /// The cache's points for this start, else `calibrate` and keep its points in the cache; says
    /// which (`/v1/model`'s `calibration`).
    async fn calibrate_or_reuse(
        &self,
        sizes: &[((u32, u32), bool)],
        cache: &CalibrationCache,
    ) -> anyhow::Result<String> {
        let path = cache.path();
        match cache.load() {
            Ok(saved) => {
                self.cost.seed(&saved.cost);
                self.host.model.seed(&saved.memory);
                tracing::info!(file = %path.display(), measured_unix_s = saved.measured_unix_s, "the cost model's and host-memory model's first points reused from the calibration cache");
                return Ok(format!(
                    "reused: {} (measured at {} s since the epoch)",
                    path.display(),
                    saved.measured_unix_s
                ));
            }
            Err(Miss::Unusable(why)) => {
                tracing::warn!(why = %why, "the calibration cache's file is not usable; measuring again")
            }
            Err(Miss::Absent) => {}
        }
        self.calibrate(sizes).await?;
        Ok(
            match cache.save(self.cost.points(), self.host.model.points()) {
                Ok(path) => {
                    tracing::info!(file = %path.display(), "calibration saved for later starts");
                    format!("measured, saved: {}", path.display())
                }
                Err(e) => {
                    tracing::warn!(file = %path.display(), error = %e, "the calibration could not be saved");
                    "measured".to_string()
                }
            },
        )
    }

    /// Seeds the latency budget's cost model: after the warm-up's one-off costs are forgotten, each
    /// head (the aggregated one too) runs alone at two plane counts at each warm-up size (the batched warm-up paid the first-run
    /// costs); at an upsampled size (marked true), the binary head only.
    async fn calibrate(&self, sizes: &[((u32, u32), bool)]) -> anyhow::Result<()> {
        self.cost.forget();
        // and at half the first size, so the host-memory model has two sizes of each head and can
        // tell what grows with the pixels from what does not (a quarter of the pixels: quick)
        let mut sizes = sizes.to_vec();
        if let Some(&((h, w), _)) = sizes.iter().find(|(_, up)| !up) {
            let half = (h / 2, w / 2);
            if self.size_limit.check("--warmup", half.1, half.0).is_ok()
                && !sizes.iter().any(|(s, _)| *s == half)
            {
                sizes.push((half, false));
            }
        }
        let mut queries = Vec::new();
        if let Some(rules) = self.capabilities.binary {
            queries.push(DepthParams {
                mode: Some("binary".into()),
                disparity: Some(rules.max_disparity as f64 / 2.0),
                ..Default::default()
            });
            queries.push(DepthParams {
                mode: Some("quantized".into()),
                levels: Some(5.min(rules.max_levels())),
                ..Default::default()
            });
        }
        let binary = queries.len();
        if let Some(rules) = self.capabilities.continuous {
            // each continuous head the bundle has: the learned one, and the aggregated one
            let heads = match self.capabilities.aggregation {
                Some(_) => &["regnet", "sgm"][..],
                None => &["regnet"][..],
            };
            for head in heads {
                for span in [rules.range_multiple, 8 * rules.plane_step] {
                    queries.push(DepthParams {
                        mode: Some("selective".into()),
                        min: Some(0.0),
                        max: Some(span.min(rules.max_disparity) as f64),
                        head: Some(head.to_string()),
                        ..Default::default()
                    });
                }
            }
        }
        for &((h, w), upscaled) in &sizes {
            let t = Instant::now();
            let img = RgbImage {
                width: w,
                height: h,
                pixels: vec![0.5; (w * h * 3) as usize],
            };
            let queries = if upscaled {
                &queries[..binary]
            } else {
                &queries[..]
            };
            for q in queries {
                let work = Work::Depth(self.validate(q)?);
                let pair = Pair {
                    left: img.clone(),
                    right: img.clone(),
                    decode: Duration::ZERO,
                };
                self.execute(&work, pair, Output::Arrays, None, Instant::now())
                    .await
                    .map_err(|e| anyhow::anyhow!("calibrating {h}x{w} {q:?}: {e}"))?;
            }
            tracing::info!(size = %format!("{h}x{w}"), ms = t.elapsed().as_millis() as u64, "measured the cost model's first points");
        }
        Ok(())
    }
}
