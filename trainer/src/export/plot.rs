//! PNG pictures, pure Rust (plotters' bitmap backend, encoded with the `png` crate): the top-down
//! path of a recording and learning curves of training logs (the protocol's curves and sweeps
//! are in `protocol_plot`).
//!
//! Text is drawn with an embedded subset of DejaVu Sans (printable ASCII; licence in
//! `font/LICENSE`), so no system font library is needed.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Deserialize;
use tasktokens_runtime::format::write_atomically;

use super::recording::Recording;

/// The embedded font (DejaVu Sans, subset to printable ASCII).
const FONT: &[u8] = include_bytes!("font/DejaVuSans-subset.ttf");

/// Size of the trajectory picture (pixels).
pub const TRAJECTORY_SIZE: (u32, u32) = (900, 900);
/// Size of the learning-curve picture (pixels).
pub const LEARNING_CURVE_SIZE: (u32, u32) = (1000, 900);

/// Distinct colours (the "tab10" set) for label segments and logs.
pub(super) const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
const UNLABELLED: RGBColor = RGBColor(90, 90, 90);
const START: RGBColor = RGBColor(0, 150, 0);
const END: RGBColor = RGBColor(200, 0, 0);

fn register_font() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if !ok {
        bail!("the embedded font could not be loaded");
    }
    Ok(())
}

/// Points `(x, y)` of one drawn line.
type Line = Vec<(f64, f64)>;

pub(super) fn plot_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e}")
}

/// Draws on a white `w x h` RGB canvas and returns the PNG bytes.
pub(super) fn render_png(
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>,
) -> Result<Vec<u8>> {
    register_font()?;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        draw(&root)?;
        root.present().map_err(plot_err)?;
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        writer.write_image_data(&rgb)?;
        writer.finish()?;
    }
    Ok(out)
}

pub(super) fn save_png(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomically(path, bytes)?;
    Ok(())
}

/// Pads `[lo, hi]` by `frac` of its span (at least `min_pad`).
fn padded(lo: f64, hi: f64, frac: f64, min_pad: f64) -> (f64, f64) {
    let pad = ((hi - lo) * frac).max(min_pad);
    (lo - pad, hi + pad)
}

/// Top-down view (x/y in metres, equal scale) of the pelvis path of a recording, coloured by
/// label segment, with the marker points (triangles in the colour of their frame's label), the start (green circle) and end (red cross) and a
/// legend of the labels; written as a PNG of [`TRAJECTORY_SIZE`] (through a temporary file).
pub fn trajectory_png(recording: &Recording, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    let bytes = trajectory_png_bytes(recording).with_context(|| format!("{}", path.display()))?;
    save_png(path, &bytes)
}

/// [`trajectory_png`] into memory.
pub fn trajectory_png_bytes(recording: &Recording) -> Result<Vec<u8>> {
    recording.validate()?;
    if recording.is_empty() {
        bail!("the recording has no frames: no path to draw");
    }
    let root_body = 0;
    let path: Vec<(f64, f64)> = recording
        .frames
        .iter()
        .map(|f| {
            let p = f[root_body].position;
            (p[0] as f64, p[1] as f64)
        })
        .collect();
    // Distinct marker points (a target repeated every frame is drawn once), with their frames.
    let mut markers: Vec<(usize, (f64, f64))> = Vec::new();
    for &(f, p) in &recording.markers {
        let q = (p[0] as f64, p[1] as f64);
        if !markers
            .iter()
            .any(|(_, m)| (m.0 - q.0).abs() < 1e-3 && (m.1 - q.1).abs() < 1e-3)
        {
            markers.push((f, q));
        }
    }
    let labels = recording.distinct_labels();
    let colour_of = |label: &Option<String>| match label {
        Some(l) => {
            let k = labels.iter().position(|x| x == l).unwrap_or(0);
            PALETTE[k % PALETTE.len()]
        }
        None => UNLABELLED,
    };
    // Runs of frames with the same label; each run also takes the next run's first point so the
    // drawn path stays connected.
    let mut segments: Vec<(Option<String>, Line)> = Vec::new();
    for (f, p) in path.iter().enumerate() {
        let l = &recording.labels[f];
        match segments.last_mut() {
            Some((sl, pts)) if sl == l => pts.push(*p),
            Some((_, pts)) => {
                pts.push(*p);
                segments.push((l.clone(), vec![*p]));
            }
            None => segments.push((l.clone(), vec![*p])),
        }
    }
    let all = path.iter().chain(markers.iter().map(|(_, m)| m));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    let (x0, x1) = padded(x0, x1, 0.08, 0.5);
    let (y0, y1) = padded(y0, y1, 0.08, 0.5);
    render_png(TRAJECTORY_SIZE, |root| {
        let caption = format!(
            "Pelvis path, top view ({} frames, {:.1} s)",
            recording.num_frames(),
            recording.num_frames() as f64 * recording.frame_time
        );
        let build = |xr: (f64, f64), yr: (f64, f64)| {
            ChartBuilder::on(root)
                .caption(&caption, ("sans-serif", 24))
                .margin(20)
                .x_label_area_size(45)
                .y_label_area_size(60)
                .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        };
        // Equal scale: widen the shorter range to the plotting area's aspect ratio.
        let (pw, ph) = build((x0, x1), (y0, y1))
            .map_err(plot_err)?
            .plotting_area()
            .dim_in_pixel();
        let per_px = ((x1 - x0) / pw as f64).max((y1 - y0) / ph as f64);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let hw = per_px * pw as f64 / 2.0;
        let hh = per_px * ph as f64 / 2.0;
        let mut chart = build((cx - hw, cx + hw), (cy - hh, cy + hh)).map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .label_style(("sans-serif", 15))
            .axis_desc_style(("sans-serif", 17))
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(205, 205, 205))
            .draw()
            .map_err(plot_err)?;
        let mut legend_done: Vec<Option<String>> = Vec::new();
        for (label, pts) in &segments {
            let c = colour_of(label);
            let series = chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(3)))
                .map_err(plot_err)?;
            if !legend_done.contains(label) {
                legend_done.push(label.clone());
                let name = label.clone().unwrap_or_else(|| "(no label)".to_string());
                series.label(name).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
                });
            }
        }
        if !markers.is_empty() {
            let series = chart
                .draw_series(markers.iter().map(|&(f, m)| {
                    let c = colour_of(&recording.labels[f]);
                    TriangleMarker::new(m, 9, c.filled())
                }))
                .map_err(plot_err)?;
            series
                .label("marker")
                .legend(|(x, y)| TriangleMarker::new((x + 10, y), 7, UNLABELLED.filled()));
        }
        let start = path[0];
        let end = *path.last().expect("non-empty");
        chart
            .draw_series(std::iter::once(Circle::new(start, 8, START.filled())))
            .map_err(plot_err)?
            .label("start")
            .legend(|(x, y)| Circle::new((x + 10, y), 6, START.filled()));
        chart
            .draw_series(std::iter::once(Cross::new(end, 9, END.stroke_width(4))))
            .map_err(plot_err)?
            .label("end")
            .legend(|(x, y)| Cross::new((x + 10, y), 6, END.stroke_width(3)));
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight, 16)?;
        Ok(())
    })
}

/// Draws `chart`'s legend in the project's style: on white, with a black border, at `position`,
/// in a `font_size` sans-serif.
pub(crate) fn draw_legend<'a, DB, CT>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
    font_size: u32,
) -> Result<()>
where
    DB: DrawingBackend + 'a,
    CT: CoordTranslate,
{
    chart
        .configure_series_labels()
        .position(position)
        .label_font(("sans-serif", font_size))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)
}

/// A training log to plot, with the name its curves get in the legend.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedLog {
    /// Legend name (e.g. the method or seed).
    pub name: String,
    /// The JSON-lines log (`log.jsonl` of `tasktokens train`).
    pub path: PathBuf,
}

impl std::str::FromStr for NamedLog {
    type Err = String;

    /// `name=path`, or a bare path named after its folder (`runs/seed0/log.jsonl` -> `seed0`).
    fn from_str(s: &str) -> Result<Self, String> {
        if let Some((name, path)) = s.split_once('=') {
            if name.is_empty() || path.is_empty() {
                return Err(format!("expected NAME=PATH, found {s:?}"));
            }
            return Ok(NamedLog {
                name: name.to_string(),
                path: PathBuf::from(path),
            });
        }
        if s.is_empty() {
            return Err("expected NAME=PATH or PATH, found an empty string".to_string());
        }
        let path = PathBuf::from(s);
        let name = path
            .parent()
            .and_then(|p| p.file_name())
            .or_else(|| path.file_stem())
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| s.to_string());
        Ok(NamedLog { name, path })
    }
}

/// One PPO update of a training log: the fields of `UpdateStats` the learning curve uses.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct LogPoint {
    /// Environment steps so far.
    pub env_steps: u64,
    /// Mean reward per step in the rollout (`None` where the log holds null).
    pub mean_reward: Option<f64>,
    /// Fraction of ended episodes that succeeded (`None` where the log holds null).
    pub success_rate: Option<f64>,
    /// Episodes that ended in the rollout, where logged (the success rate of an update that
    /// ended none is not drawn).
    #[serde(default)]
    pub episodes: Option<u64>,
}

/// Reads a training log (JSON lines, one object per PPO update; blank lines skipped).
pub fn read_training_log(path: impl AsRef<Path>) -> Result<Vec<LogPoint>> {
    let path = path.as_ref();
    let out: Vec<LogPoint> = crate::jsonl::read_json_lines(
        path,
        "training log",
        "an update record with env_steps, mean_reward and success_rate",
    )?;
    if out.is_empty() {
        bail!("training log {} has no updates", path.display());
    }
    Ok(out)
}

pub(super) fn format_steps(v: f64) -> String {
    let a = v.abs();
    if a >= 1e9 {
        format!("{:.1}G", v / 1e9)
    } else if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e3 {
        format!("{:.0}k", v / 1e3)
    } else {
        format!("{v:.0}")
    }
}

/// Learning curves: mean reward (top) and success rate (bottom) against environment steps, one
/// colour per log, written as a PNG of [`LEARNING_CURVE_SIZE`] (through a temporary file).
pub fn learning_curve_png(logs: &[NamedLog], out_path: impl AsRef<Path>) -> Result<()> {
    let out_path = out_path.as_ref();
    let bytes =
        learning_curve_png_bytes(logs).with_context(|| format!("{}", out_path.display()))?;
    save_png(out_path, &bytes)
}

/// [`learning_curve_png`] into memory.
pub fn learning_curve_png_bytes(logs: &[NamedLog]) -> Result<Vec<u8>> {
    if logs.is_empty() {
        bail!("no training logs to plot");
    }
    let data: Vec<(String, Vec<LogPoint>)> = logs
        .iter()
        .map(|l| Ok((l.name.clone(), read_training_log(&l.path)?)))
        .collect::<Result<_>>()?;
    let finite = |v: Option<f64>| v.filter(|v| v.is_finite());
    let reward: Vec<Line> = data
        .iter()
        .map(|(_, pts)| {
            pts.iter()
                .filter_map(|p| Some((p.env_steps as f64, finite(p.mean_reward)?)))
                .collect()
        })
        .collect();
    let success: Vec<Line> = data
        .iter()
        .map(|(_, pts)| {
            pts.iter()
                .filter(|p| p.episodes != Some(0))
                .filter_map(|p| Some((p.env_steps as f64, finite(p.success_rate)?)))
                .collect()
        })
        .collect();
    let x_max = data
        .iter()
        .flat_map(|(_, p)| p.iter().map(|p| p.env_steps as f64))
        .fold(0.0, f64::max)
        .max(1.0);
    let (r0, r1) = reward
        .iter()
        .flatten()
        .fold((f64::MAX, f64::MIN), |(a, b), &(_, y)| (a.min(y), b.max(y)));
    let (r0, r1) = if r0 > r1 {
        (0.0, 1.0)
    } else {
        padded(r0, r1, 0.06, 0.05)
    };
    render_png(LEARNING_CURVE_SIZE, |root| {
        let panels = root.split_evenly((2, 1));
        let panel_specs = [
            (
                "Mean reward per step",
                "mean reward",
                reward.as_slice(),
                (r0, r1),
            ),
            (
                "Success rate",
                "success rate",
                success.as_slice(),
                (-0.02, 1.02),
            ),
        ];
        for (area, (title, ydesc, series, (y0, y1))) in panels.iter().zip(panel_specs) {
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 22))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..x_max * 1.02, y0..y1)
                .map_err(plot_err)?;
            chart
                .configure_mesh()
                .x_desc("environment steps")
                .y_desc(ydesc)
                .x_label_formatter(&|v| format_steps(*v))
                .label_style(("sans-serif", 15))
                .axis_desc_style(("sans-serif", 17))
                .light_line_style(RGBColor(235, 235, 235))
                .bold_line_style(RGBColor(205, 205, 205))
                .draw()
                .map_err(plot_err)?;
            for (k, pts) in series.iter().enumerate() {
                let c = PALETTE[k % PALETTE.len()];
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                    .map_err(plot_err)?
                    .label(data[k].0.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
                    });
                if pts.len() <= 60 {
                    chart
                        .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                        .map_err(plot_err)?;
                }
            }
            draw_legend(&mut chart, SeriesLabelPosition::LowerRight, 15)?;
        }
        Ok(())
    })
}

/// Size of one pose's cell on a contact sheet (pixels).
pub const POSE_CELL_SIZE: (u32, u32) = (300, 340);

/// A contact sheet of `poses` evenly spaced frames of a recording: per frame a side view
/// (x forward to the right, z up; blue, the character's left side darker) and a front view (y to
/// the left, z up; orange) of the skeleton's bones, each centred on the pelvis, with the ground
/// line, the frame's time and (in a recording of several labels) its label; titled with the
/// labels in order; written as a PNG (through a temporary file).
pub fn pose_sheet_png(recording: &Recording, poses: usize, path: impl AsRef<Path>) -> Result<()> {
    save_png(path.as_ref(), &pose_sheet_png_bytes(recording, poses)?)
}

/// The PNG bytes of [`pose_sheet_png`].
pub fn pose_sheet_png_bytes(recording: &Recording, poses: usize) -> Result<Vec<u8>> {
    recording.validate()?;
    if recording.is_empty() || poses == 0 {
        bail!("a contact sheet needs frames and at least one pose");
    }
    let n = poses.min(recording.num_frames());
    let frames: Vec<usize> = (0..n)
        .map(|k| {
            if n == 1 {
                0
            } else {
                k * (recording.num_frames() - 1) / (n - 1)
            }
        })
        .collect();
    let cols = n.min(6);
    let rows = n.div_ceil(cols);
    let (cw, ch) = POSE_CELL_SIZE;
    let size = (cw * cols as u32, ch * rows as u32 + 30);
    let skeleton = &recording.skeleton;
    let left = |name: &str| name.starts_with("L_");
    render_png(size, |root| {
        let labels = recording.distinct_labels();
        let title = format!(
            "{}: {} of {} frames ({:.2} s); side view (blue) and front view (orange)",
            if labels.is_empty() {
                "motion".to_string()
            } else {
                labels.join(", ")
            },
            n,
            recording.num_frames(),
            recording.frame_time * (recording.num_frames() - 1) as f64
        );
        root.draw(&Text::new(title, (10, 8), ("sans-serif", 16).into_font()))
            .map_err(plot_err)?;
        let metre = 130.0;
        for (k, &f) in frames.iter().enumerate() {
            let states = &recording.frames[f];
            let (cx, cy) = (
                (k % cols) as i32 * cw as i32,
                30 + (k / cols) as i32 * ch as i32,
            );
            let pelvis = states[0].position;
            let ground_y = cy + ch as i32 - 40;
            let px = |h: f32, z: f32, centre: i32| -> (i32, i32) {
                (centre + (h * metre) as i32, ground_y - (z * metre) as i32)
            };
            let side_c = cx + cw as i32 / 4 + 5;
            let front_c = cx + 3 * cw as i32 / 4 - 5;
            root.draw(&PathElement::new(
                vec![(cx + 8, ground_y), (cx + cw as i32 - 8, ground_y)],
                BLACK.mix(0.4),
            ))
            .map_err(plot_err)?;
            for (b, parent) in skeleton.parents.iter().enumerate() {
                let Some(p) = parent else { continue };
                let (a, c) = (states[*p].position, states[b].position);
                let side_colour = if left(&skeleton.names[b]) {
                    RGBColor(20, 60, 160)
                } else {
                    RGBColor(90, 150, 230)
                };
                let front_colour = if left(&skeleton.names[b]) {
                    RGBColor(200, 90, 0)
                } else {
                    RGBColor(250, 170, 80)
                };
                let side = vec![
                    px(a[0] - pelvis[0], a[2], side_c),
                    px(c[0] - pelvis[0], c[2], side_c),
                ];
                // Front view: the character's left (+y) is drawn on the picture's right.
                let front = vec![
                    px(a[1] - pelvis[1], a[2], front_c),
                    px(c[1] - pelvis[1], c[2], front_c),
                ];
                root.draw(&PathElement::new(side, side_colour.stroke_width(3)))
                    .map_err(plot_err)?;
                root.draw(&PathElement::new(front, front_colour.stroke_width(3)))
                    .map_err(plot_err)?;
            }
            let mut label = format!("frame {f}, {:.2} s", f as f64 * recording.frame_time);
            if labels.len() > 1 {
                if let Some(l) = &recording.labels[f] {
                    label = format!("{label}, {l}");
                }
            }
            root.draw(&Text::new(
                label,
                (cx + 10, ground_y + 10),
                ("sans-serif", 14).into_font(),
            ))
            .map_err(plot_err)?;
        }
        Ok(())
    })
}
