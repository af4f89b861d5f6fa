//! Standard stereo calibration files, recognised by their content, read into a [`Calibration`]:
//!
//! - **Middlebury** `calib.txt` (2014+): `cam0=[f 0 cx; 0 f cy; 0 0 1]`, `cam1=[…]`, `doffs=` (px, the
//!   principal points' x difference), `baseline=` in millimetres, `width=`, `height=`.
//! - **KITTI** `calib_cam_to_cam.txt`: the rectified projections `P_rect_02` / `P_rect_03` (3×4, row
//!   major); f = P[0][0], (cx, cy) = (P[0][2], P[1][2]), baseline = (P2[0][3] − P3[0][3]) / f, doffs =
//!   P3[0][2] − P2[0][2]; the size from `S_rect_02`.
//! - **OpenCV FileStorage** YAML or XML holding the `Q` matrix of `stereoRectify` (with `imageSize`,
//!   `image_width`/`image_height` when present): Q = [1 0 0 −cx; 0 1 0 −cy; 0 0 0 f; 0 0 −1/Tx
//!   (cx − cx′)/Tx], so baseline = 1/Q[3][2] and doffs = Q[3][3]/Q[3][2]. Tx is in the units of the
//!   calibration target: metres expected.
//!
//!   The same file may hold the raw cameras (`stereoRectify`'s inputs and outputs M1 D1 M2 D2 R1 R2
//!   P1 P2; K1/K2 for M1/M2): then the pair can be rectified by the server ([`read`]), and the
//!   calibration is the rectified projections' (Q is not needed).
//! - **ROS `camera_info` YAML**, one per camera ([`camera_info`]; camera_calibration_parsers'
//!   format: `image_width`, `image_height`, `camera_matrix`, `distortion_model`,
//!   `distortion_coefficients`, `rectification_matrix`, `projection_matrix`).
//!
//! Every failure is `bad_calibration` naming the line or field.

use crate::cameras::{Camera, DistortionModel, StereoCameras};
use crate::{Calibration, RequestError};

fn bad(msg: String) -> RequestError {
    RequestError::Calibration(msg)
}

/// The format of a calibration file, by content.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CalibFormat {
    Middlebury,
    Kitti,
    OpencvYaml,
    OpencvXml,
}

impl CalibFormat {
    pub fn detect(text: &str) -> Option<CalibFormat> {
        let t = text.trim_start_matches('\u{feff}').trim_start();
        if t.starts_with("<?xml") || t.contains("<opencv_storage") {
            Some(CalibFormat::OpencvXml)
        } else if t.starts_with("%YAML") || t.contains("!!opencv-matrix") {
            Some(CalibFormat::OpencvYaml)
        } else if t.contains("P_rect_02") {
            Some(CalibFormat::Kitti)
        } else if t.lines().any(|l| l.trim_start().starts_with("cam0=")) {
            Some(CalibFormat::Middlebury)
        } else {
            None
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            CalibFormat::Middlebury => "Middlebury calib.txt",
            CalibFormat::Kitti => "KITTI calib_cam_to_cam.txt",
            CalibFormat::OpencvYaml => "OpenCV YAML",
            CalibFormat::OpencvXml => "OpenCV XML",
        }
    }
}

/// A calibration file as read: the rectified pair's calibration, and the raw cameras when the file
/// describes them (OpenCV's stereoRectify matrices).
#[derive(Debug, Clone, PartialEq)]
pub struct CalibFile {
    pub calibration: Calibration,
    pub cameras: Option<StereoCameras>,
}

/// Reads a calibration file (UTF-8 text).
pub fn parse(bytes: &[u8]) -> Result<Calibration, RequestError> {
    read(bytes).map(|f| f.calibration)
}

/// Reads a calibration file (UTF-8 text), with the raw cameras where it has them.
pub fn read(bytes: &[u8]) -> Result<CalibFile, RequestError> {
    let text = std::str::from_utf8(bytes)
        .map_err(|_| bad("the calibration file is not UTF-8 text".into()))?;
    let format = CalibFormat::detect(text).ok_or_else(|| {
        bad("the calibration file is none of: Middlebury calib.txt (cam0=…), KITTI calib_cam_to_cam.txt (P_rect_02/P_rect_03), OpenCV FileStorage YAML/XML with a Q matrix or the stereoRectify matrices (M1 D1 M2 D2 R1 R2 P1 P2)".into())
    })?;
    let plain = |c: Result<Calibration, RequestError>| {
        c.map(|calibration| CalibFile {
            calibration,
            cameras: None,
        })
    };
    let c = match format {
        CalibFormat::Middlebury => plain(middlebury(text)),
        CalibFormat::Kitti => plain(kitti(text)),
        CalibFormat::OpencvYaml => opencv(text, yaml_matrix, yaml_size),
        CalibFormat::OpencvXml => opencv(text, xml_matrix, xml_size),
    };
    c.map_err(|e| match e {
        RequestError::Calibration(m) => bad(format!("{}: {m}", format.as_str())),
        other => other,
    })
}

/// Reads one camera's ROS `camera_info` YAML (`which` names it in errors: "calib_left").
pub fn camera_info(which: &str, bytes: &[u8]) -> Result<Camera, RequestError> {
    let in_file = |m: String| bad(format!("{which} (ROS camera_info YAML): {m}"));
    let text = std::str::from_utf8(bytes).map_err(|_| in_file("not UTF-8 text".into()))?;
    let scalar = |k: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{k}:")).map(str::trim))
            .map(|v| v.trim_matches(|c| c == '"' || c == '\''))
    };
    let dimension = |k: &str| -> Result<u32, RequestError> {
        let v = scalar(k).ok_or_else(|| in_file(format!("no {k}")))?;
        v.parse()
            .map_err(|_| in_file(format!("{k}: {v:?} is not a whole number")))
    };
    let size = (dimension("image_width")?, dimension("image_height")?);
    let matrix = |k: &str, shape: Option<(usize, usize)>| -> Result<Vec<f64>, RequestError> {
        let (rows, cols, data) = yaml_matrix(text, k)
            .map_err(|e| in_file(e.to_string()))?
            .ok_or_else(|| in_file(format!("no {k}")))?;
        if rows * cols != data.len() || shape.is_some_and(|s| s != (rows, cols)) {
            return Err(in_file(format!(
                "{k} is {rows}x{cols} with {} values{}",
                data.len(),
                shape.map_or(String::new(), |(r, c)| format!("; it must be {r}x{c}"))
            )));
        }
        Ok(data)
    };
    let k = matrix("camera_matrix", Some((3, 3)))?;
    let d = matrix("distortion_coefficients", None)?;
    let r = matrix("rectification_matrix", Some((3, 3)))?;
    let p = matrix("projection_matrix", Some((3, 4)))?;
    let model = match scalar("distortion_model") {
        Some(m) => DistortionModel::parse(m, &d),
        None => DistortionModel::from_count(d.len()),
    }
    .map_err(|e| in_file(e.to_string()))?;
    Camera::new(which, size, model, &d, &k, &r, &p)
}

fn numbers(what: &str, s: &str) -> Result<Vec<f64>, RequestError> {
    s.split(|c: char| c.is_whitespace() || c == ',' || c == ';')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(format!("{what}: {t:?} is not a number")))
        })
        .collect()
}

fn middlebury(text: &str) -> Result<Calibration, RequestError> {
    let mut get = std::collections::BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let Some((k, v)) = line.split_once('=') else {
            return Err(bad(format!(
                "line {}: expected key=value, got {line:?}",
                i + 1
            )));
        };
        get.insert(k.trim().to_string(), (i + 1, v.trim().to_string()));
    }
    let field = |k: &str| {
        get.get(k)
            .ok_or_else(|| bad(format!("no {k}= line")))
            .map(|(l, v)| (*l, v.as_str()))
    };
    let (line, cam0) = field("cam0")?;
    let m = numbers(
        &format!("line {line} (cam0)"),
        cam0.trim_start_matches('[').trim_end_matches(']'),
    )?;
    if m.len() != 9 {
        return Err(bad(format!(
            "line {line} (cam0): expected a 3x3 matrix [f 0 cx; 0 f cy; 0 0 1], got {} numbers",
            m.len()
        )));
    }
    let (f, cx, fy, cy) = (m[0], m[2], m[4], m[5]);
    if (f - fy).abs() > 1e-6 * f.abs().max(1.0) {
        return Err(bad(format!(
            "line {line} (cam0): fx {f} and fy {fy} differ: not a rectified camera"
        )));
    }
    let scalar = |k: &str| -> Result<f64, RequestError> {
        let (l, v) = field(k)?;
        v.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| bad(format!("line {l} ({k}): {v:?} is not a number")))
    };
    let baseline_mm = scalar("baseline")?;
    let doffs = if get.contains_key("doffs") {
        scalar("doffs")?
    } else {
        0.0
    };
    let size = match (get.contains_key("width"), get.contains_key("height")) {
        (true, true) => Some((scalar("width")? as u32, scalar("height")? as u32)),
        _ => None,
    };
    Calibration::full(f, baseline_mm / 1000.0, Some(cx), Some(cy), doffs, size)
}

fn kitti(text: &str) -> Result<Calibration, RequestError> {
    let row = |k: &str| -> Result<(usize, Vec<f64>), RequestError> {
        for (i, line) in text.lines().enumerate() {
            if let Some(v) = line.trim().strip_prefix(&format!("{k}:")) {
                return Ok((i + 1, numbers(&format!("line {} ({k})", i + 1), v)?));
            }
        }
        Err(bad(format!("no {k}: line")))
    };
    let (l2, p2) = row("P_rect_02")?;
    let (l3, p3) = row("P_rect_03")?;
    for (l, k, p) in [(l2, "P_rect_02", &p2), (l3, "P_rect_03", &p3)] {
        if p.len() != 12 {
            return Err(bad(format!(
                "line {l} ({k}): expected 12 numbers (3x4), got {}",
                p.len()
            )));
        }
    }
    let f = p2[0];
    if (p3[0] - f).abs() > 1e-6 * f.abs().max(1.0) || (p2[5] - f).abs() > 1e-6 * f.abs().max(1.0) {
        return Err(bad(format!(
            "lines {l2}, {l3}: the focal lengths of P_rect_02 and P_rect_03 differ: not a rectified pair"
        )));
    }
    if (p2[6] - p3[6]).abs() > 1e-3 {
        return Err(bad(format!(
            "lines {l2}, {l3}: the rows of the principal points differ ({} vs {}): not a rectified pair",
            p2[6], p3[6]
        )));
    }
    let baseline = (p2[3] - p3[3]) / f;
    let size = match row("S_rect_02") {
        Ok((l, s)) if s.len() == 2 => Some((s[0] as u32, s[1] as u32)).filter(|_| l > 0),
        Ok((l, _)) => return Err(bad(format!("line {l} (S_rect_02): expected width height"))),
        Err(_) => None,
    };
    Calibration::full(f, baseline, Some(p2[2]), Some(p2[6]), p3[2] - p2[2], size)
}

type MatrixReader = fn(&str, &str) -> Result<Option<(usize, usize, Vec<f64>)>, RequestError>;
type SizeReader = fn(&str) -> Result<Option<(u32, u32)>, RequestError>;

/// The raw cameras of an OpenCV file (M1 D1 M2 D2 R1 R2 P1 P2), None when it has none of them.
fn opencv_cameras(
    text: &str,
    matrix: MatrixReader,
    size: SizeReader,
) -> Result<Option<StereoCameras>, RequestError> {
    let names = [
        ["M1", "K1"],
        ["D1", "D1"],
        ["R1", "R1"],
        ["P1", "P1"],
        ["M2", "K2"],
        ["D2", "D2"],
        ["R2", "R2"],
        ["P2", "P2"],
    ];
    let mut found = Vec::new();
    for [name, or] in names {
        let m = match matrix(text, name)? {
            Some(m) => Some(m),
            None => matrix(text, or)?,
        };
        found.push((name, m));
    }
    if found.iter().all(|(_, m)| m.is_none()) {
        return Ok(None);
    }
    let missing: Vec<&str> = found
        .iter()
        .filter(|(_, m)| m.is_none())
        .map(|(n, _)| *n)
        .collect();
    if !missing.is_empty() {
        return Err(bad(format!(
            "the raw cameras need M1 D1 R1 P1 M2 D2 R2 P2; missing {}",
            missing.join(" ")
        )));
    }
    let size = size(text)?.unwrap_or((0, 0));
    let values: Vec<Vec<f64>> = found
        .into_iter()
        .map(|(_, m)| m.expect("all found").2)
        .collect();
    let camera = |which: &str, at: usize| {
        let d = &values[at + 1];
        let model = DistortionModel::from_count(d.len())?;
        Camera::new(
            which,
            size,
            model,
            d,
            &values[at],
            &values[at + 2],
            &values[at + 3],
        )
    };
    StereoCameras::new(camera("camera 1", 0)?, camera("camera 2", 4)?).map(Some)
}

fn opencv(text: &str, matrix: MatrixReader, size: SizeReader) -> Result<CalibFile, RequestError> {
    if let Some(cameras) = opencv_cameras(text, matrix, size)? {
        return Ok(CalibFile {
            calibration: cameras.calibration()?,
            cameras: Some(cameras),
        });
    }
    let (rows, cols, q) = matrix(text, "Q")?.ok_or_else(|| bad("no Q matrix".into()))?;
    if (rows, cols) != (4, 4) || q.len() != 16 {
        return Err(bad(format!(
            "Q must be 4x4, got {rows}x{cols} with {} values",
            q.len()
        )));
    }
    let at = |r: usize, c: usize| q[r * 4 + c];
    let rectified = at(0, 0) == 1.0
        && at(0, 1) == 0.0
        && at(0, 2) == 0.0
        && at(1, 0) == 0.0
        && at(1, 1) == 1.0
        && at(1, 2) == 0.0
        && at(2, 0) == 0.0
        && at(2, 1) == 0.0
        && at(2, 2) == 0.0
        && at(3, 0) == 0.0
        && at(3, 1) == 0.0;
    if !rectified || at(3, 2) == 0.0 {
        return Err(bad(
            "Q is not the disparity-to-depth matrix of a rectified pair (stereoRectify's [1 0 0 -cx; 0 1 0 -cy; 0 0 0 f; 0 0 -1/Tx (cx-cx')/Tx])".into(),
        ));
    }
    let (cx, cy, f) = (-at(0, 3), -at(1, 3), at(2, 3));
    let baseline = 1.0 / at(3, 2);
    let doffs = at(3, 3) / at(3, 2);
    Ok(CalibFile {
        calibration: Calibration::full(f, baseline, Some(cx), Some(cy), doffs, size(text)?)?,
        cameras: None,
    })
}

/// The body of `name: !!opencv-matrix` in FileStorage YAML: rows, cols, data.
fn yaml_matrix(text: &str, name: &str) -> Result<Option<(usize, usize, Vec<f64>)>, RequestError> {
    let key = format!("{name}:");
    let Some(start) = text
        .lines()
        .scan(0, |off, l| {
            let at = *off;
            *off += l.len() + 1;
            Some((at, l))
        })
        .find(|(_, l)| l.trim_start().starts_with(&key))
        .map(|(at, _)| at)
    else {
        return Ok(None);
    };
    let body = &text[start + key.len()..];
    let field = |k: &str| -> Result<&str, RequestError> {
        let i = body
            .find(&format!("{k}:"))
            .ok_or_else(|| bad(format!("{name} has no {k}")))?;
        Ok(&body[i + k.len() + 1..])
    };
    let int = |k: &str| -> Result<usize, RequestError> {
        let v = field(k)?;
        let v = v.lines().next().unwrap_or("").trim();
        v.parse()
            .map_err(|_| bad(format!("{name}.{k}: {v:?} is not a whole number")))
    };
    let (rows, cols) = (int("rows")?, int("cols")?);
    let data = field("data")?;
    let open = data
        .find('[')
        .ok_or_else(|| bad(format!("{name}.data: expected [ … ]")))?;
    let close = data.find(']').ok_or_else(|| {
        bad(format!(
            "{name}.data: the list is not closed (truncated file?)"
        ))
    })?;
    if close < open {
        return Err(bad(format!("{name}.data: expected [ … ]")));
    }
    let values = numbers(&format!("{name}.data"), &data[open + 1..close])?;
    Ok(Some((rows, cols, values)))
}

fn yaml_size(text: &str) -> Result<Option<(u32, u32)>, RequestError> {
    for line in text.lines() {
        let l = line.trim();
        if let Some(v) = l.strip_prefix("imageSize:") {
            let n = numbers(
                "imageSize",
                v.trim().trim_start_matches('[').trim_end_matches(']'),
            )?;
            if n.len() == 2 {
                return Ok(Some((n[0] as u32, n[1] as u32)));
            }
        }
    }
    let scalar = |k: &str| {
        text.lines()
            .find_map(|l| l.trim().strip_prefix(&format!("{k}:")).map(str::trim))
            .and_then(|v| v.parse::<u32>().ok())
    };
    Ok(scalar("image_width").zip(scalar("image_height")))
}

fn xml_tag<'a>(text: &'a str, tag: &str) -> Option<&'a str> {
    let open = text.find(&format!("<{tag}"))?;
    let after = &text[open + tag.len() + 1..];
    // `<Q type_id=…>` or `<Q>`, not `<Qx>`
    if !after.starts_with('>') && !after.starts_with(' ') {
        return None;
    }
    let gt = after.find('>')?;
    let body = &after[gt + 1..];
    let close = body.find(&format!("</{tag}>"))?;
    Some(&body[..close])
}

fn xml_matrix(text: &str, name: &str) -> Result<Option<(usize, usize, Vec<f64>)>, RequestError> {
    if !text.contains(&format!("<{name}")) {
        return Ok(None);
    }
    let body = xml_tag(text, name)
        .ok_or_else(|| bad(format!("<{name}> is not closed (truncated file?)")))?;
    let int = |k: &str| -> Result<usize, RequestError> {
        let v = xml_tag(body, k).ok_or_else(|| bad(format!("<{name}> has no <{k}>")))?;
        v.trim().parse().map_err(|_| {
            bad(format!(
                "<{name}><{k}>: {:?} is not a whole number",
                v.trim()
            ))
        })
    };
    let (rows, cols) = (int("rows")?, int("cols")?);
    let data = xml_tag(body, "data").ok_or_else(|| bad(format!("<{name}> has no <data>")))?;
    Ok(Some((
        rows,
        cols,
        numbers(&format!("<{name}><data>"), data)?,
    )))
}

fn xml_size(text: &str) -> Result<Option<(u32, u32)>, RequestError> {
    if let Some(v) = xml_tag(text, "imageSize") {
        let n = numbers("<imageSize>", v)?;
        if n.len() == 2 {
            return Ok(Some((n[0] as u32, n[1] as u32)));
        }
    }
    let scalar = |k: &str| xml_tag(text, k).and_then(|v| v.trim().parse::<u32>().ok());
    Ok(scalar("image_width").zip(scalar("image_height")))
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIDDLEBURY: &str = "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
isint=0
vmin=31
vmax=257
dyavg=0.918
dymax=1.516
";

    const KITTI: &str = "calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 1 0 0 0 1 0 0 0 1
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
";

    fn yaml(q: &str) -> String {
        format!("%YAML:1.0\n---\nimageSize: [ 1242, 375 ]\nQ: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: [ {q} ]\n")
    }

    const Q: &str =
        "1., 0., 0., -609.5593, 0., 1., 0., -172.854, 0., 0., 0., 721.5377, 0., 0., 1.8772, 0.";

    #[test]
    fn reads_the_three_formats() {
        let m = parse(MIDDLEBURY.as_bytes()).unwrap();
        assert_eq!(m.focal_px, 3997.684);
        assert!((m.baseline_m - 0.193001).abs() < 1e-12);
        assert_eq!(
            (m.cx, m.cy, m.doffs),
            (Some(1176.728), Some(1011.728), 131.111)
        );
        assert_eq!(m.image_size, Some((2964, 1988)));
        let k = parse(KITTI.as_bytes()).unwrap();
        assert_eq!(k.focal_px, 721.5377);
        assert!((k.baseline_m - 0.5327).abs() < 1e-3, "{}", k.baseline_m);
        assert_eq!((k.cx, k.cy, k.doffs), (Some(609.5593), Some(172.854), 0.0));
        assert_eq!(k.image_size, Some((1242, 375)));
        let y = parse(yaml(Q).as_bytes()).unwrap();
        assert_eq!(y.focal_px, 721.5377);
        assert!((y.baseline_m - 1.0 / 1.8772).abs() < 1e-12);
        assert_eq!((y.cx, y.cy, y.doffs), (Some(609.5593), Some(172.854), 0.0));
        assert_eq!(y.image_size, Some((1242, 375)));
        let xml = format!(
            "<?xml version=\"1.0\"?>\n<opencv_storage>\n<image_width>1242</image_width>\n<image_height>375</image_height>\n<Q type_id=\"opencv-matrix\">\n  <rows>4</rows>\n  <cols>4</cols>\n  <dt>d</dt>\n  <data>\n    {}</data></Q>\n</opencv_storage>\n",
            Q.replace(',', " ")
        );
        assert_eq!(parse(xml.as_bytes()).unwrap(), y);
    }

    #[test]
    fn bad_files_name_what_is_wrong() {
        let cases: Vec<(String, &str)> = vec![
            ("hello".into(), "none of"),
            (MIDDLEBURY.replace("baseline=193.001\n", ""), "no baseline="),
            (
                MIDDLEBURY.replace("baseline=193.001", "baseline=abc"),
                "line 4 (baseline)",
            ),
            (
                MIDDLEBURY.replace("3997.684 0 1176.728;", "3997.684 0;"),
                "line 1 (cam0)",
            ),
            (
                MIDDLEBURY.replace("baseline=193.001", "baseline=0"),
                "baseline",
            ),
            (
                KITTI[..KITTI.find("P_rect_03").unwrap()].to_string(),
                "no P_rect_03",
            ),
            (KITTI.replace("-3.395242e+02", "4.485728e+01"), "baseline"),
            (
                KITTI.replace("1.728540e+02 2.199936e+00", "1.900000e+02 2.199936e+00"),
                "rows of the principal points",
            ),
            (yaml(Q)[..yaml(Q).len() - 20].to_string(), "truncated"),
            (
                yaml(&Q.replace("0., 0., 0., 721.5377", "0., 0.2, 0., 721.5377")),
                "not the disparity-to-depth matrix",
            ),
            (yaml("1., 0., 0."), "4x4"),
            (yaml(&Q.replace("1.8772", "0.0018772")), "implausible"),
        ];
        for (text, want) in cases {
            let e = parse(text.as_bytes()).expect_err(want);
            assert_eq!(e.code(), "bad_calibration");
            assert!(e.to_string().contains(want), "{want}: {e}");
        }
        assert!(parse(&[0xff, 0xfe]).is_err());
    }

    /// One camera's `camera_info` YAML as camera_calibration_parsers writes it.
    pub(crate) fn camera_info_yaml(tx: f64) -> String {
        format!(
            "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo/left\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [430.2, 0, 311.7, 0, 430.9, 242.1,\n    0, 0, 1]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.363, 0.1121, 0.0011, -0.0004, 0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [0.9999, 0.0012, -0.0131, -0.0012, 1, 0.0003, 0.0131, -0.0003, 0.9999]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [404.1, 0, 320.2, {tx}, 0, 404.1, 240.5, 0, 0, 0, 1, 0]\n"
        )
    }

    #[test]
    fn reads_ros_camera_info_and_opencv_stereo_cameras() {
        let left = camera_info("calib_left", camera_info_yaml(0.0).as_bytes()).unwrap();
        let right = camera_info("calib_right", camera_info_yaml(-48.492).as_bytes()).unwrap();
        assert_eq!(
            (left.width, left.height, left.model),
            (640, 480, DistortionModel::PlumbBob)
        );
        assert_eq!(
            (left.k[0], left.k[8], left.d[0], left.p[2]),
            (430.2, 1.0, -0.363, 320.2)
        );
        let rig = StereoCameras::new(left, right).unwrap();
        let c = rig.calibration().unwrap();
        assert_eq!(
            (c.focal_px, c.cx, c.cy, c.doffs),
            (404.1, Some(320.2), Some(240.5), 0.0)
        );
        assert!((c.baseline_m - 0.12).abs() < 1e-9, "{}", c.baseline_m);

        // OpenCV: stereo_calib's intrinsics and extrinsics in one file, 8 coefficients: rational
        let m = |name: &str, r: usize, c: usize, data: &str| {
            format!("{name}: !!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n   data: [ {data} ]\n")
        };
        let k = "700., 0., 320., 0., 700., 240., 0., 0., 1.";
        let d = "0.01, -0.02, 0., 0., 0., 0.001, 0., 0.";
        let i = "1., 0., 0., 0., 1., 0., 0., 0., 1.";
        let file = [
            "%YAML:1.0\n---\nimageSize: [ 640, 480 ]\n".to_string(),
            m("M1", 3, 3, k),
            m("D1", 1, 8, d),
            m("M2", 3, 3, k),
            m("D2", 1, 8, d),
            m("R1", 3, 3, i),
            m("R2", 3, 3, i),
            m(
                "P1",
                3,
                4,
                "690., 0., 318., 0., 0., 690., 241., 0., 0., 0., 1., 0.",
            ),
            m(
                "P2",
                3,
                4,
                "690., 0., 318., -69., 0., 690., 241., 0., 0., 0., 1., 0.",
            ),
        ]
        .concat();
        let f = read(file.as_bytes()).unwrap();
        let cams = f.cameras.unwrap();
        assert_eq!(cams.left.model, DistortionModel::RationalPolynomial);
        assert_eq!(cams.size(), Some((640, 480)));
        assert_eq!(f.calibration.focal_px, 690.0);
        assert!((f.calibration.baseline_m - 0.1).abs() < 1e-12);
        // a file with some of the matrices names the rest
        let e = read(file.replace("P2:", "X2:").as_bytes()).unwrap_err();
        assert!(e.to_string().contains("missing P2"), "{e}");
        // a Q-only file has no cameras
        assert!(read(yaml(Q).as_bytes()).unwrap().cameras.is_none());

        for (bad, want) in [
            (
                camera_info_yaml(0.0).replace("image_width: 640\n", ""),
                "no image_width",
            ),
            (
                camera_info_yaml(0.0)
                    .replace("distortion_model: plumb_bob", "distortion_model: fov"),
                "\"fov\" is not",
            ),
            (
                camera_info_yaml(0.0).replace("  rows: 3\n  cols: 4", "  rows: 3\n  cols: 3"),
                "projection_matrix is 3x3 with 12 values",
            ),
            (
                camera_info_yaml(0.0).replace("\n    0, 0, 1]", "\n    0, 0]"),
                "camera_matrix is 3x3 with 8",
            ),
        ] {
            let e = camera_info("calib_left", bad.as_bytes()).unwrap_err();
            assert!(
                e.to_string().contains("calib_left") && e.to_string().contains(want),
                "{want}: {e}"
            );
        }
        let swapped = StereoCameras::new(
            camera_info("calib_left", camera_info_yaml(-48.492).as_bytes()).unwrap(),
            camera_info("calib_right", camera_info_yaml(0.0).as_bytes()).unwrap(),
        );
        assert!(swapped.unwrap_err().to_string().contains("swapped"));
    }
}
