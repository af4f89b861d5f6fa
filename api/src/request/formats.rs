//! The modes, the output formats, and the one table of which mode answers in which format with
//! which encoding.

use super::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    Binary,
    Quantized,
    Selective,
    Full,
}

impl Mode {
    pub const ALL: [Mode; 4] = [Mode::Binary, Mode::Quantized, Mode::Selective, Mode::Full];

    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Binary => "binary",
            Mode::Quantized => "quantized",
            Mode::Selective => "selective",
            Mode::Full => "full",
        }
    }

    pub fn parse(s: &str) -> Result<Mode, RequestError> {
        match s {
            "binary" => Ok(Mode::Binary),
            "quantized" => Ok(Mode::Quantized),
            "selective" => Ok(Mode::Selective),
            "full" => Ok(Mode::Full),
            other => Err(RequestError::UnknownMode(other.to_string())),
        }
    }

    /// Binary and quantized run on the binary head (SegRefine); selective and full on the continuous head.
    pub fn uses_continuous_head(&self) -> bool {
        matches!(self, Mode::Selective | Mode::Full)
    }

    /// The formats this mode answers in (from [`ENCODINGS`]), in the table's order.
    pub fn formats(&self) -> Vec<OutputFormat> {
        ENCODINGS
            .iter()
            .filter(|(m, _, _)| m == self)
            .map(|(_, f, _)| *f)
            .collect()
    }

    /// How this mode encodes `format`, or None when it does not answer in it.
    pub fn encoding(&self, format: OutputFormat) -> Option<Encoding> {
        ENCODINGS
            .iter()
            .find(|(m, f, _)| m == self && *f == format)
            .map(|(_, _, e)| *e)
    }
}

/// What the bytes of an answer hold, for one mode and format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Encoding {
    /// 8-bit mask, 255 = closer than the plane.
    Mask,
    /// 8-bit 255·P(closer).
    Confidence8,
    /// The left view with the pixels closer than the plane tinted.
    FenceOverlay,
    /// 8-bit level index (0 = farther than every plane).
    Levels,
    /// Levels colour-mapped.
    LevelColors,
    /// 16-bit KITTI disparity (value = d·256, 0 = none).
    Disparity16,
    /// Disparity colour-mapped (selective: closer white, farther black).
    DisparityColors,
    /// 8-bit labels: 0 = farther than the range, 1 = inside, 2 = closer.
    Labels,
    /// float32 H×W `.npy`: binary confidence, quantized bin-midpoint disparity, selective/full
    /// disparity.
    Npy,
    /// The JSON summary alone.
    Json,
    /// float32 H×W `.npy` depth in metres, Z = f·B / (d + doffs): NaN unknown; selective +Inf farther
    /// than the range, −Inf closer (REP 117).
    DepthNpy,
    /// 16-bit PNG depth in millimetres, 0 = invalid (REP 118 16UC1).
    Depth16,
    /// Disparity as a Middlebury PFM (little-endian float32, rows bottom to top).
    Pfm,
    /// Binary little-endian PLY point cloud (x y z metres in the left camera's frame, r g b).
    Ply,
    /// float32 H×W `.npy`: each pixel's disparity uncertainty σ, px (NaN where it has no disparity).
    SigmaNpy,
    /// 16-bit PNG σ·256 px (the KITTI disparity convention), 0 where the pixel has no disparity.
    Sigma16,
    /// float32 H×W `.npy`: the depth's σ in metres, σ_Z = Z²·σ_d / (f·B) (NaN where none).
    SigmaMetresNpy,
}

impl Encoding {
    /// Whether the encoding needs the rig's calibration (metres and geometry).
    pub fn metric(&self) -> bool {
        matches!(
            self,
            Encoding::DepthNpy | Encoding::Depth16 | Encoding::Ply | Encoding::SigmaMetresNpy
        )
    }
}

/// The one table of answers: which formats each mode takes and what each holds. Validation
/// ([`Mode::formats`], [`Mode::encoding`]) and the server's rendering both read it.
pub const ENCODINGS: &[(Mode, OutputFormat, Encoding)] = &[
    (Mode::Binary, OutputFormat::Png, Encoding::Mask),
    (
        Mode::Binary,
        OutputFormat::Confidence,
        Encoding::Confidence8,
    ),
    (Mode::Binary, OutputFormat::Color, Encoding::FenceOverlay),
    (Mode::Binary, OutputFormat::Npy, Encoding::Npy),
    (Mode::Binary, OutputFormat::Json, Encoding::Json),
    (Mode::Binary, OutputFormat::Ply, Encoding::Ply),
    (Mode::Quantized, OutputFormat::Png, Encoding::Levels),
    (Mode::Quantized, OutputFormat::Color, Encoding::LevelColors),
    (Mode::Quantized, OutputFormat::Npy, Encoding::Npy),
    (Mode::Quantized, OutputFormat::Json, Encoding::Json),
    (Mode::Quantized, OutputFormat::Depth, Encoding::DepthNpy),
    (Mode::Quantized, OutputFormat::Depth16, Encoding::Depth16),
    (Mode::Quantized, OutputFormat::Pfm, Encoding::Pfm),
    (Mode::Quantized, OutputFormat::Ply, Encoding::Ply),
    (
        Mode::Quantized,
        OutputFormat::Uncertainty,
        Encoding::SigmaNpy,
    ),
    (
        Mode::Quantized,
        OutputFormat::Uncertainty16,
        Encoding::Sigma16,
    ),
    (
        Mode::Quantized,
        OutputFormat::UncertaintyM,
        Encoding::SigmaMetresNpy,
    ),
    (Mode::Selective, OutputFormat::Png, Encoding::Disparity16),
    (Mode::Selective, OutputFormat::Labels, Encoding::Labels),
    (
        Mode::Selective,
        OutputFormat::Color,
        Encoding::DisparityColors,
    ),
    (Mode::Selective, OutputFormat::Npy, Encoding::Npy),
    (Mode::Selective, OutputFormat::Json, Encoding::Json),
    (Mode::Selective, OutputFormat::Depth, Encoding::DepthNpy),
    (Mode::Selective, OutputFormat::Depth16, Encoding::Depth16),
    (Mode::Selective, OutputFormat::Pfm, Encoding::Pfm),
    (Mode::Selective, OutputFormat::Ply, Encoding::Ply),
    (
        Mode::Selective,
        OutputFormat::Uncertainty,
        Encoding::SigmaNpy,
    ),
    (
        Mode::Selective,
        OutputFormat::Uncertainty16,
        Encoding::Sigma16,
    ),
    (
        Mode::Selective,
        OutputFormat::UncertaintyM,
        Encoding::SigmaMetresNpy,
    ),
    (Mode::Full, OutputFormat::Png, Encoding::Disparity16),
    (Mode::Full, OutputFormat::Color, Encoding::DisparityColors),
    (Mode::Full, OutputFormat::Npy, Encoding::Npy),
    (Mode::Full, OutputFormat::Json, Encoding::Json),
    (Mode::Full, OutputFormat::Depth, Encoding::DepthNpy),
    (Mode::Full, OutputFormat::Depth16, Encoding::Depth16),
    (Mode::Full, OutputFormat::Pfm, Encoding::Pfm),
    (Mode::Full, OutputFormat::Ply, Encoding::Ply),
    (Mode::Full, OutputFormat::Uncertainty, Encoding::SigmaNpy),
    (Mode::Full, OutputFormat::Uncertainty16, Encoding::Sigma16),
    (
        Mode::Full,
        OutputFormat::UncertaintyM,
        Encoding::SigmaMetresNpy,
    ),
];

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How the answer is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OutputFormat {
    /// binary: 8-bit mask (255 = closer); quantized: 8-bit level index; selective/full: 16-bit KITTI
    /// disparity (value = d·256, 0 = none).
    Png,
    /// binary: 8-bit 255·P(closer).
    Confidence,
    /// A colour-mapped picture for people.
    Color,
    /// float32 H×W `.npy`: binary confidence, quantized bin-midpoint disparity, selective/full disparity
    /// (NaN where selective labels a pixel closer/farther than the range).
    Npy,
    /// Metadata and summary statistics.
    Json,
    /// selective: 8-bit labels, 0 = farther than the range, 1 = inside, 2 = closer.
    Labels,
    /// float32 `.npy` depth in metres (needs calibration).
    Depth,
    /// 16-bit PNG depth in millimetres, 0 = invalid (needs calibration).
    Depth16,
    /// Disparity as Middlebury PFM.
    Pfm,
    /// Binary PLY point cloud in metres with colours (needs calibration).
    Ply,
    /// float32 `.npy` of each pixel's disparity uncertainty σ, px.
    Uncertainty,
    /// 16-bit PNG of σ·256 px.
    Uncertainty16,
    /// float32 `.npy` of the depth's σ, metres (needs calibration).
    UncertaintyM,
}

impl OutputFormat {
    pub const ALL: [OutputFormat; 13] = [
        OutputFormat::Png,
        OutputFormat::Confidence,
        OutputFormat::Color,
        OutputFormat::Npy,
        OutputFormat::Json,
        OutputFormat::Labels,
        OutputFormat::Depth,
        OutputFormat::Depth16,
        OutputFormat::Pfm,
        OutputFormat::Ply,
        OutputFormat::Uncertainty,
        OutputFormat::Uncertainty16,
        OutputFormat::UncertaintyM,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            OutputFormat::Png => "png",
            OutputFormat::Confidence => "confidence",
            OutputFormat::Color => "color",
            OutputFormat::Npy => "npy",
            OutputFormat::Json => "json",
            OutputFormat::Labels => "labels",
            OutputFormat::Depth => "depth",
            OutputFormat::Depth16 => "depth16",
            OutputFormat::Pfm => "pfm",
            OutputFormat::Ply => "ply",
            OutputFormat::Uncertainty => "uncertainty",
            OutputFormat::Uncertainty16 => "uncertainty16",
            OutputFormat::UncertaintyM => "uncertainty_m",
        }
    }

    pub fn parse(s: &str) -> Result<OutputFormat, RequestError> {
        OutputFormat::ALL
            .into_iter()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| {
                RequestError::UnknownFormat(
                    s.to_string(),
                    join(OutputFormat::ALL.iter().map(|f| f.as_str())),
                )
            })
    }

    /// The file name extension of an answer in this format.
    pub fn extension(&self) -> &'static str {
        match self.content_type() {
            "image/png" => "png",
            "application/x-npy" => "npy",
            "application/json" => "json",
            "image/x-portable-floatmap" => "pfm",
            _ => "ply",
        }
    }

    pub fn content_type(&self) -> &'static str {
        match self {
            OutputFormat::Png
            | OutputFormat::Confidence
            | OutputFormat::Color
            | OutputFormat::Labels
            | OutputFormat::Depth16
            | OutputFormat::Uncertainty16 => "image/png",
            OutputFormat::Npy
            | OutputFormat::Depth
            | OutputFormat::Uncertainty
            | OutputFormat::UncertaintyM => "application/x-npy",
            OutputFormat::Json => "application/json",
            OutputFormat::Pfm => "image/x-portable-floatmap",
            OutputFormat::Ply => "application/x-ply",
        }
    }
}

impl fmt::Display for OutputFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}
