//! A request's parameters checked against each other and against the model's plane rules, into
//! the [`DepthRequest`] the server runs.

use super::*;

impl DepthParams {
    /// The calibration the parameters give: the fields, a file, or the raw cameras' rectified
    /// projections (one of the three).
    pub fn calibration(&self) -> Result<Option<Calibration>, RequestError> {
        let given = [
            ("focal_px", self.focal_px.is_some()),
            ("baseline_m", self.baseline_m.is_some()),
            ("cx", self.cx.is_some()),
            ("cy", self.cy.is_some()),
            ("doffs", self.doffs.is_some()),
        ];
        if let Some(file) = self.calibration_file {
            if let Some((name, _)) = given.iter().find(|(_, g)| *g) {
                return Err(RequestError::Conflict("calib", name));
            }
            return Ok(Some(file));
        }
        if let Some(cameras) = &self.cameras {
            if let Some((name, _)) = given.iter().find(|(_, g)| *g) {
                return Err(RequestError::Conflict("calib_left/calib_right", name));
            }
            return cameras.calibration().map(Some);
        }
        match (self.focal_px, self.baseline_m) {
            (Some(f), Some(b)) => {
                Calibration::full(f, b, self.cx, self.cy, self.doffs.unwrap_or(0.0), None).map(Some)
            }
            (None, None) => match given.iter().find(|(_, g)| *g) {
                Some((name, _)) => Err(RequestError::MissingParameter(
                    "focal_px",
                    match *name {
                        "cx" => "cx needs focal_px and baseline_m",
                        "cy" => "cy needs focal_px and baseline_m",
                        _ => "doffs needs focal_px and baseline_m",
                    },
                )),
                None => Ok(None),
            },
            (Some(_), None) => Err(RequestError::MissingParameter(
                "baseline_m",
                "focal_px needs baseline_m (metres)",
            )),
            (None, Some(_)) => Err(RequestError::MissingParameter(
                "focal_px",
                "baseline_m needs focal_px (pixels)",
            )),
        }
    }

    /// The cameras to rectify the pair with, when `rectify` asks for it.
    pub fn rectification(
        &self,
    ) -> Result<Option<std::sync::Arc<crate::cameras::StereoCameras>>, RequestError> {
        match (self.rectify, &self.cameras) {
            (false, _) => Ok(None),
            (true, Some(c)) => Ok(Some(c.clone())),
            (true, None) => Err(RequestError::Calibration(
                "rectify needs both raw cameras' calibration: calib_left and calib_right parts (ROS camera_info YAML), or a calib file with OpenCV's stereoRectify matrices (M1 D1 M2 D2 R1 R2 P1 P2); gRPC: calibration.left_camera and right_camera".into(),
            )),
        }
    }

    fn need_calibration(cal: Option<Calibration>, what: &str) -> Result<Calibration, RequestError> {
        cal.ok_or_else(|| {
            RequestError::Calibration(format!(
                "{what} is in metres and needs the calibration: add focal_px and baseline_m (or a calib file)"
            ))
        })
    }

    /// Checks everything against the model's capabilities and resolves the plane plan, in steps: the
    /// mode and its format, the calibration and what needs it, the parameters the mode takes, its
    /// planes, then the options every mode shares.
    pub fn validate(&self, caps: &Capabilities) -> Result<DepthRequest, RequestError> {
        let (mode, rules) = self.mode(caps)?;
        let (format, encoding) = self.format(mode)?;
        let cal = self.calibration()?;
        let rectify = self.rectification()?;
        self.check_calibration_needs(cal, format, encoding)?;
        // a point cloud may be cut at a depth (selective: its range does that)
        let cloud = format == OutputFormat::Ply && mode != Mode::Selective;
        self.check_mode_parameters(mode, cloud)?;
        let plan = self.plane_plan(mode, rules, cal)?;
        if self.timeout_ms == Some(0) {
            return Err(RequestError::BadParameter {
                name: "timeout_ms".into(),
                expected: "at least 1",
                value: "0".into(),
            });
        }
        let cloud_max_depth_m = self.cloud_max_depth(cloud)?;
        let budget_ms = self
            .budget_ms
            .map(|b| crate::budget::check_budget("budget_ms", b))
            .transpose()?;
        let cdf = match &self.cdf {
            None => Cdf::default(),
            Some(c) => Cdf::parse(c)?,
        };
        if cdf == Cdf::Paper && mode.uses_continuous_head() && !caps.paper_cdf {
            return Err(RequestError::BadParameter {
                name: "cdf".into(),
                expected: "monotone for this model (its continuous head has no paper graph)",
                value: "paper".into(),
            });
        }
        let head = self.head(mode, caps, cdf)?;
        let uncertainty_bound = self.uncertainty_bound(cal)?;
        let min_confidence = match self.min_confidence {
            Some(c) if !(c > 0.5 && c <= 1.0) => {
                return Err(RequestError::BadParameter {
                    name: "min_confidence".into(),
                    expected: "a confidence above 0.5 and at most 1",
                    value: fmt_num(c),
                })
            }
            c => c,
        };
        let upscale = match &self.upscale {
            None => Upscale::Off,
            Some(u) => Upscale::parse(u)?,
        };
        let max_plane = plan.planes().last().copied().unwrap_or(0);
        upscale.check(caps.upscale.as_ref(), max_plane, rules.max_disparity)?;
        Ok(DepthRequest {
            plan,
            cdf,
            head,
            uncertainty_bound,
            min_confidence,
            format,
            encoding,
            calibration: cal,
            timeout_ms: self.timeout_ms,
            budget_ms,
            cloud_max_depth_m,
            point_cloud: self.point_cloud,
            upscale,
            rectify,
        })
    }

    /// The mode, and the plane rules of the head it runs on.
    fn mode<'c>(&self, caps: &'c Capabilities) -> Result<(Mode, &'c PlaneRules), RequestError> {
        let mode = Mode::parse(self.mode.as_deref().ok_or(RequestError::MissingParameter(
            "mode",
            "use mode=binary, quantized, selective or full",
        ))?)?;
        match caps.rules(mode) {
            Some(rules) => Ok((mode, rules)),
            None => Err(RequestError::ModeNotSupported(
                mode.to_string(),
                join(caps.modes().iter().map(|m| m.as_str())),
            )),
        }
    }

    /// The format (default png) and what it holds for the mode.
    fn format(&self, mode: Mode) -> Result<(OutputFormat, Encoding), RequestError> {
        let format = match &self.format {
            None => OutputFormat::Png,
            Some(f) => OutputFormat::parse(f)?,
        };
        match mode.encoding(format) {
            Some(encoding) => Ok((format, encoding)),
            None => Err(RequestError::FormatNotForMode {
                format: format.to_string(),
                mode: mode.to_string(),
                allowed: join(mode.formats().iter().map(|f| f.as_str())),
            }),
        }
    }

    /// Outputs in metres and point clouds need the calibration.
    fn check_calibration_needs(
        &self,
        cal: Option<Calibration>,
        format: OutputFormat,
        encoding: Encoding,
    ) -> Result<(), RequestError> {
        if self.point_cloud && cal.is_none() {
            return Err(RequestError::Calibration(
                "point_cloud is in metres and needs the calibration (focal_px and baseline_m, or a file)".into(),
            ));
        }
        if encoding.metric() && cal.is_none() {
            return Err(RequestError::Calibration(format!(
                "format={format} is in metres and needs the calibration: add focal_px and baseline_m (and cx, cy, doffs if not the defaults), or send a calib file"
            )));
        }
        Ok(())
    }

    /// Each mode takes only its own plane parameters (`cloud`: a point cloud, which may be cut at a
    /// depth).
    fn check_mode_parameters(&self, mode: Mode, cloud: bool) -> Result<(), RequestError> {
        let present = [
            ("disparity", self.disparity.is_some()),
            ("depth_m", self.depth_m.is_some()),
            ("levels", self.levels.is_some()),
            ("planes", self.planes.is_some()),
            ("depths_m", self.depths_m.is_some()),
            ("min", self.min.is_some()),
            ("max", self.max.is_some()),
            ("min_depth_m", self.min_depth_m.is_some()),
            ("max_depth_m", self.max_depth_m.is_some()),
            ("cdf", self.cdf.is_some()),
            ("upscale", self.upscale.is_some()),
            ("head", self.head.is_some()),
            ("max_uncertainty_px", self.max_uncertainty_px.is_some()),
            ("max_uncertainty_m", self.max_uncertainty_m.is_some()),
            ("keep", self.keep.is_some()),
            ("min_confidence", self.min_confidence.is_some()),
        ];
        let allowed: &[&str] = match (mode, cloud) {
            (Mode::Binary, false) => &["disparity", "depth_m", "upscale", "min_confidence"],
            (Mode::Binary, true) => &[
                "disparity",
                "depth_m",
                "max_depth_m",
                "upscale",
                "min_confidence",
            ],
            (Mode::Quantized, false) => &["levels", "planes", "depths_m", "cdf", "upscale", "head"],
            (Mode::Quantized, true) => &[
                "levels",
                "planes",
                "depths_m",
                "cdf",
                "max_depth_m",
                "upscale",
                "head",
            ],
            (Mode::Selective, _) => &["min", "max", "min_depth_m", "max_depth_m", "cdf", "head"],
            (Mode::Full, false) => &["cdf", "head"],
            (Mode::Full, true) => &["cdf", "max_depth_m", "head"],
        };
        // every mode with a disparity takes an uncertainty bound
        let bounds = ["max_uncertainty_px", "max_uncertainty_m", "keep"];
        let allowed: Vec<&str> = match mode {
            Mode::Binary => allowed.to_vec(),
            _ => allowed.iter().chain(&bounds).copied().collect(),
        };
        match present.iter().find(|(n, p)| *p && !allowed.contains(n)) {
            Some((name, _)) => Err(RequestError::BadParameter {
                name: name.to_string(),
                expected: "absent for this mode",
                value: format!("(mode={mode})"),
            }),
            None => Ok(()),
        }
    }

    /// The planes the mode tests.
    fn plane_plan(
        &self,
        mode: Mode,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<PlanePlan, RequestError> {
        Ok(match mode {
            Mode::Binary => PlanePlan::Binary {
                plane_px: rules.snap(self.binary_plane(rules, cal)?)?,
            },
            Mode::Quantized => PlanePlan::Quantized {
                planes_px: self.quantized_planes(rules, cal)?,
            },
            Mode::Selective => {
                let (lo, hi) = self.selective_bounds(rules, cal)?;
                let (d_min, d_max) = rules.selective_range(lo, hi)?;
                PlanePlan::Selective(PlaneRange {
                    d_min_px: d_min,
                    d_max_px: d_max,
                    step_px: rules.plane_step,
                })
            }
            Mode::Full => PlanePlan::Full(PlaneRange {
                d_min_px: 0,
                d_max_px: rules.max_disparity,
                step_px: rules.plane_step,
            }),
        })
    }

    /// Binary: the plane, px (given in px or metres).
    fn binary_plane(
        &self,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<f64, RequestError> {
        match (self.disparity, self.depth_m) {
            (Some(_), Some(_)) => Err(RequestError::Conflict("disparity", "depth_m")),
            (Some(d), None) => Ok(d),
            (None, Some(z)) => metres_to_px(Self::need_calibration(cal, "depth_m")?, "depth_m", z, rules),
            (None, None) => Err(RequestError::MissingParameter(
                "disparity",
                "binary needs the plane: disparity=D (px) or depth_m=Z with focal_px and baseline_m",
            )),
        }
    }

    /// Quantized: uniform levels, explicit planes in px, or depths in metres (any order).
    fn quantized_planes(
        &self,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<Vec<u32>, RequestError> {
        match (self.levels, &self.planes, &self.depths_m) {
            (Some(n), None, None) => rules.uniform_levels(n),
            (None, Some(p), None) => rules.explicit_planes(p),
            (None, None, Some(z)) => {
                let c = Self::need_calibration(cal, "depths_m")?;
                let mut d = z
                    .iter()
                    .map(|&z| metres_to_px(c, "depths_m", z, rules))
                    .collect::<Result<Vec<_>, _>>()?;
                d.sort_by(|a, b| a.total_cmp(b));
                rules.explicit_planes(&d)
            }
            (None, None, None) => Err(RequestError::MissingParameter(
                "levels",
                "quantized needs levels=N, planes=d1,d2,... (px) or depths_m=z1,z2,...",
            )),
            (Some(_), Some(_), _) => Err(RequestError::Conflict("levels", "planes")),
            (Some(_), _, Some(_)) => Err(RequestError::Conflict("levels", "depths_m")),
            (_, Some(_), Some(_)) => Err(RequestError::Conflict("planes", "depths_m")),
        }
    }

    /// Selective: the range's bounds in px (given in px, or in metres: the far depth is the small
    /// disparity).
    fn selective_bounds(
        &self,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<(f64, f64), RequestError> {
        let px = self.min.is_some() || self.max.is_some();
        let m = self.min_depth_m.is_some() || self.max_depth_m.is_some();
        if px && m {
            return Err(RequestError::Conflict("min/max", "min_depth_m/max_depth_m"));
        }
        if !m {
            let lo = self.min.ok_or(RequestError::MissingParameter(
                "min",
                "selective needs min=A and max=B (px)",
            ))?;
            let hi = self.max.ok_or(RequestError::MissingParameter(
                "max",
                "selective needs min=A and max=B (px)",
            ))?;
            return Ok((lo, hi));
        }
        let c = Self::need_calibration(cal, "min_depth_m/max_depth_m")?;
        let near = self.min_depth_m.ok_or(RequestError::MissingParameter(
            "min_depth_m",
            "selective in metres needs min_depth_m and max_depth_m",
        ))?;
        let far = self.max_depth_m.ok_or(RequestError::MissingParameter(
            "max_depth_m",
            "selective in metres needs min_depth_m and max_depth_m",
        ))?;
        if near.partial_cmp(&far) != Some(std::cmp::Ordering::Less) {
            return Err(RequestError::Planes(format!(
                "min_depth_m must be smaller than max_depth_m, got {} and {}",
                fmt_num(near),
                fmt_num(far)
            )));
        }
        Ok((
            metres_to_px(c, "max_depth_m", far, rules)?,
            metres_to_px(c, "min_depth_m", near, rules)?,
        ))
    }

    /// `format=ply` outside selective: the depth beyond which points are left out.
    fn cloud_max_depth(&self, cloud: bool) -> Result<Option<f64>, RequestError> {
        match (cloud, self.max_depth_m) {
            (true, Some(z)) if z.is_finite() && z > 0.0 => Ok(Some(z)),
            (true, Some(z)) => Err(RequestError::BadParameter {
                name: "max_depth_m".into(),
                expected: "a positive number of metres",
                value: fmt_num(z),
            }),
            _ => Ok(None),
        }
    }

    /// At most one uncertainty bound, in range (metres need the calibration).
    fn uncertainty_bound(
        &self,
        cal: Option<Calibration>,
    ) -> Result<Option<UncertaintyBound>, RequestError> {
        let given = [
            ("max_uncertainty_px", self.max_uncertainty_px),
            ("max_uncertainty_m", self.max_uncertainty_m),
            ("keep", self.keep),
        ];
        let mut set = given.iter().filter(|(_, v)| v.is_some());
        let Some(&(name, Some(v))) = set.next() else {
            return Ok(None);
        };
        if let Some((other, _)) = set.next() {
            return Err(RequestError::Conflict(name, other));
        }
        let bad = |expected: &'static str| RequestError::BadParameter {
            name: name.into(),
            expected,
            value: fmt_num(v),
        };
        Ok(Some(match name {
            "keep" if v > 0.0 && v <= 1.0 => UncertaintyBound::Keep(v),
            "keep" => return Err(bad("a fraction above 0 and at most 1")),
            _ if v <= 0.0 => return Err(bad("a positive bound")),
            "max_uncertainty_px" => UncertaintyBound::MaxPx(v),
            _ => {
                Self::need_calibration(cal, "max_uncertainty_m")?;
                UncertaintyBound::MaxMetres(v)
            }
        }))
    }

    /// The head that reads the mode's confidences: the one asked (`head=`), or the bundle's default.
    fn head(&self, mode: Mode, caps: &Capabilities, cdf: Cdf) -> Result<DepthHead, RequestError> {
        let agg = caps.aggregation.as_ref();
        let (allowed, default): (&[DepthHead], DepthHead) = match mode {
            Mode::Binary => return Ok(DepthHead::Argmax),
            Mode::Quantized => (
                &[DepthHead::Argmax, DepthHead::Sgm],
                if agg.is_some_and(|a| a.default_quantized) {
                    DepthHead::Sgm
                } else {
                    DepthHead::Argmax
                },
            ),
            Mode::Selective | Mode::Full => (
                &[DepthHead::Sgm, DepthHead::Regnet],
                if agg.is_some_and(|a| a.default_continuous) && cdf == Cdf::Monotone {
                    DepthHead::Sgm
                } else {
                    DepthHead::Regnet
                },
            ),
        };
        let Some(asked) = &self.head else {
            return Ok(default);
        };
        let bad = |expected: &'static str| RequestError::BadParameter {
            name: "head".into(),
            expected,
            value: asked.clone(),
        };
        let head = DepthHead::parse(asked).ok_or_else(|| bad("argmax, sgm or regnet"))?;
        if !allowed.contains(&head) {
            return Err(bad(match mode {
                Mode::Quantized => "argmax or sgm for quantized",
                _ => "sgm or regnet for selective and full",
            }));
        }
        if head == DepthHead::Sgm && agg.is_none() {
            return Err(bad(
                "not sgm for this model (its bundle has no aggregated head)",
            ));
        }
        if head == DepthHead::Sgm && cdf == Cdf::Paper {
            return Err(RequestError::Conflict("head=sgm", "cdf=paper"));
        }
        Ok(head)
    }
}

fn metres_to_px(
    c: Calibration,
    name: &str,
    z: f64,
    rules: &PlaneRules,
) -> Result<f64, RequestError> {
    let d = c.disparity_px(z)?;
    if d > rules.max_disparity as f64 {
        let closest = c.fb() / rules.max_disparity as f64;
        return Err(RequestError::Calibration(format!(
            "{name} {} m is a disparity of {} px, beyond the model's {} px; with this calibration the closest testable depth is {} m",
            fmt_num(z),
            fmt_fixed(d, 1),
            rules.max_disparity,
            fmt_fixed(closest, 3)
        )));
    }
    Ok(d)
}
