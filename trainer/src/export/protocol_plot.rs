//! Pictures of results under the paper's protocol: learning curves of `train --eval-every`
//! (success against environment steps) and the out-of-distribution sweeps of `eval
//! --friction-scale / --gravity-scale` (the paper's Figure 4). Each line is one method; where
//! it has several runs (seeds) it is their mean with a band of one standard deviation, where it
//! has one, that run with its Wilson 95% interval.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use serde::Deserialize;

use super::plot::{draw_legend, format_steps, plot_err, render_png, save_png, PALETTE};
use crate::eval::curve::{read_curve, CurvePoint};
use crate::eval::Rate;

/// Size of a protocol learning-curve picture (pixels).
pub const PROTOCOL_CURVE_SIZE: (u32, u32) = (1000, 900);
/// Size of a sweep picture, friction and gravity side by side (pixels).
pub const SWEEP_SIZE: (u32, u32) = (1400, 600);

/// One method's runs to draw as one line: its legend name and a result file per run.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedRuns {
    /// Legend name (e.g. the method).
    pub name: String,
    /// One file per run (seed): `curve.jsonl` of `train --eval-every`, or the `--json` of an
    /// `eval` sweep.
    pub paths: Vec<PathBuf>,
}

impl std::str::FromStr for NamedRuns {
    type Err = String;

    /// `NAME=PATH[,PATH...]`.
    fn from_str(s: &str) -> Result<Self, String> {
        let Some((name, paths)) = s.split_once('=') else {
            return Err(format!("expected NAME=PATH[,PATH...], found {s:?}"));
        };
        let paths: Vec<PathBuf> = paths.split(',').map(PathBuf::from).collect();
        if name.is_empty() || paths.iter().any(|p| p.as_os_str().is_empty()) {
            return Err(format!("expected NAME=PATH[,PATH...], found {s:?}"));
        }
        Ok(NamedRuns {
            name: name.to_string(),
            paths,
        })
    }
}

/// One drawn point: x, the success (mean over runs) and its band.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandPoint {
    /// Environment steps, or the scale of a sweep.
    pub x: f64,
    /// Success (0-1): the run's, or the mean of the runs'.
    pub mean: f64,
    /// Lower edge of the band: the Wilson interval of one run, the mean - one standard
    /// deviation of several (sample deviation, clamped to [0, 1]).
    pub low: f64,
    /// Upper edge of the band.
    pub high: f64,
    /// Runs averaged.
    pub runs: usize,
}

/// The point of `rates` (one per run, at the same x).
fn band_point(x: f64, rates: &[Rate]) -> BandPoint {
    let n = rates.len();
    let mean = rates.iter().map(|r| r.rate).sum::<f64>() / n as f64;
    let (low, high) = if n == 1 {
        (rates[0].interval[0], rates[0].interval[1])
    } else {
        let var = rates.iter().map(|r| (r.rate - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let sd = var.sqrt();
        ((mean - sd).max(0.0), (mean + sd).min(1.0))
    };
    BandPoint {
        x,
        mean,
        low,
        high,
        runs: n,
    }
}

/// What a learning-curve line shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CurveMetric {
    /// The protocol's headline success (a fraction; one run's band is its Wilson interval).
    Success,
    /// The mean undiscounted return of the evaluation's episodes (one run: no band).
    MeanReturn,
}

/// A method's learning curve of `metric`: at each update every run has a point for (scored on
/// the same episodes: the same evaluation seed, environments and games), the mean over its
/// runs against environment steps.
pub fn curve_band(runs: &NamedRuns, metric: CurveMetric) -> Result<Vec<BandPoint>> {
    let mut by_update: BTreeMap<u64, Vec<CurvePoint>> = BTreeMap::new();
    let mut scored_on = None;
    for p in &runs.paths {
        let points = read_curve(p)?;
        if points.is_empty() {
            bail!("learning curve {} has no points", p.display());
        }
        for c in points {
            let on = (c.unit.clone(), c.seed, c.num_envs, c.games);
            match &scored_on {
                None => scored_on = Some(on),
                Some(o) if *o != on => bail!(
                    "{}: {} is scored on other episodes than its first run ({:?} against {:?}: unit, seed, environments, games)",
                    runs.name,
                    p.display(),
                    on,
                    o
                ),
                Some(_) => {}
            }
            by_update.entry(c.update).or_default().push(c);
        }
    }
    let n = runs.paths.len();
    let band: Vec<BandPoint> = by_update
        .into_iter()
        .filter(|(_, v)| v.len() == n)
        .map(|(update, v)| {
            let x = v[0].env_steps;
            if v.iter().any(|c| c.env_steps != x) {
                bail!(
                    "{}: the runs differ in environment steps at update {update}",
                    runs.name
                );
            }
            Ok(match metric {
                CurveMetric::Success => {
                    let rates: Vec<Rate> = v.iter().map(|c| c.success).collect();
                    band_point(x as f64, &rates)
                }
                CurveMetric::MeanReturn => {
                    let values: Vec<f64> = v.iter().map(|c| c.mean_return).collect();
                    value_point(x as f64, &values)
                }
            })
        })
        .collect::<Result<_>>()?;
    if band.is_empty() {
        bail!("{}: its runs share no scored update", runs.name);
    }
    Ok(band)
}

/// The point of `values` (one per run, at the same x): their mean, one sample standard
/// deviation either side (none for one run).
fn value_point(x: f64, values: &[f64]) -> BandPoint {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n as f64;
    let sd = match n {
        1 => 0.0,
        _ => (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt(),
    };
    BandPoint {
        x,
        mean,
        low: mean - sd,
        high: mean + sd,
        runs: n,
    }
}

/// One row of `eval --json`: the fields a sweep picture reads.
#[derive(Deserialize)]
struct SweepRowIn {
    parameter: String,
    scale: f64,
    result: SweepResultIn,
}

#[derive(Deserialize)]
struct SweepResultIn {
    success: Rate,
}

/// A method's sweep of `parameter` (`friction` or `gravity`): the mean success over its runs at
/// each scale every run has. The unscaled evaluation (scale 1 of the other parameter, or an
/// evaluation without sweeps) stands for scale 1 where a run has none of its own.
pub fn sweep_band(runs: &NamedRuns, parameter: &str) -> Result<Vec<BandPoint>> {
    let mut by_scale: BTreeMap<i64, Vec<Rate>> = BTreeMap::new();
    // Scales keyed to 1e-4, so that 0.6 read from two files is one point.
    let key = |s: f64| (s * 1e4).round() as i64;
    for p in &runs.paths {
        let text = std::fs::read_to_string(p)
            .with_context(|| format!("cannot read evaluation {}", p.display()))?;
        let rows: Vec<SweepRowIn> = serde_json::from_str(&text).map_err(|e| {
            anyhow!(
                "{} is not the --json of `tasktokens eval`: {e}",
                p.display()
            )
        })?;
        let mut mine: BTreeMap<i64, Rate> = rows
            .iter()
            .filter(|r| r.parameter == parameter)
            .map(|r| (key(r.scale), r.result.success))
            .collect();
        let unscaled = rows
            .iter()
            .find(|r| r.parameter == "none" || (r.scale - 1.0).abs() < 1e-6);
        if let (std::collections::btree_map::Entry::Vacant(e), Some(r)) =
            (mine.entry(key(1.0)), unscaled)
        {
            e.insert(r.result.success);
        }
        for (k, r) in mine {
            by_scale.entry(k).or_default().push(r);
        }
    }
    let n = runs.paths.len();
    Ok(by_scale
        .into_iter()
        .filter(|(_, v)| v.len() == n)
        .map(|(k, v)| band_point(k as f64 / 1e4, &v))
        .collect())
}

/// Learning curves under the protocol, one line per method ([`curve_band`]): the success (top)
/// and the mean return (bottom), written as a PNG of [`PROTOCOL_CURVE_SIZE`] (through a
/// temporary file). Returns the success lines it drew, per method.
pub fn protocol_curve_png(groups: &[NamedRuns], out: impl AsRef<Path>) -> Result<Bands> {
    let bands = |metric| {
        groups
            .iter()
            .map(|g| Ok((g.name.clone(), curve_band(g, metric)?)))
            .collect::<Result<Vec<_>>>()
    };
    let (success, returns) = (
        bands(CurveMetric::Success)?,
        bands(CurveMetric::MeanReturn)?,
    );
    let x_max = success
        .iter()
        .flat_map(|(_, b)| b.iter().map(|p| p.x))
        .fold(1.0, f64::max);
    let bytes = render_png(PROTOCOL_CURVE_SIZE, |root| {
        let areas = root.split_evenly((2, 1));
        let panels = [
            (
                Panel::percent("Success under the protocol", "environment steps"),
                &success,
            ),
            (
                Panel {
                    title: "Mean return per episode under the protocol".into(),
                    x_desc: "environment steps".into(),
                    y_desc: "mean return",
                    scale: 1.0,
                },
                &returns,
            ),
        ];
        for (area, (panel, bands)) in areas.iter().zip(panels) {
            draw_panel(area, &panel, (0.0, x_max * 1.02), bands, true)?;
        }
        Ok(())
    })?;
    save_png(out.as_ref(), &bytes)?;
    Ok(success)
}

/// Each method's name with its drawn line.
pub type Bands = Vec<(String, Vec<BandPoint>)>;

/// Titles and the y scale of one chart.
struct Panel {
    title: String,
    x_desc: String,
    y_desc: &'static str,
    /// Factor from the band's values to the drawn ones (100 for a percentage).
    scale: f64,
}

impl Panel {
    /// A chart of success in percent.
    fn percent(title: &str, x_desc: &str) -> Self {
        Panel {
            title: title.into(),
            x_desc: x_desc.into(),
            y_desc: "success (%)",
            scale: 100.0,
        }
    }
}

/// Success against ground friction (left) and gravity (right) scales, one line per method
/// ([`sweep_band`]), written as a PNG of [`SWEEP_SIZE`] (through a temporary file). Returns
/// the lines it drew, per parameter (`friction`, `gravity`) and method.
pub fn sweep_png(
    groups: &[NamedRuns],
    out: impl AsRef<Path>,
) -> Result<Vec<(&'static str, Bands)>> {
    let mut panels = Vec::new();
    for parameter in ["friction", "gravity"] {
        let bands = groups
            .iter()
            .map(|g| Ok((g.name.clone(), sweep_band(g, parameter)?)))
            .collect::<Result<Vec<_>>>()?;
        panels.push((parameter, bands));
    }
    if panels
        .iter()
        .all(|(_, b)| b.iter().all(|(_, p)| p.len() < 2))
    {
        bail!("the evaluations hold no sweep (eval --friction-scale or --gravity-scale) common to their runs");
    }
    let bytes = render_png(SWEEP_SIZE, |root| {
        let areas = root.split_evenly((1, 2));
        for (area, (parameter, bands)) in areas.iter().zip(&panels) {
            let (lo, hi) = bands
                .iter()
                .flat_map(|(_, b)| b.iter().map(|p| p.x))
                .fold((1.0f64, 1.0f64), |(a, b), x| (a.min(x), b.max(x)));
            let pad = ((hi - lo) * 0.04).max(0.02);
            let panel = Panel::percent(
                &format!("Success under the protocol, {parameter} scaled"),
                &format!("{parameter} scale"),
            );
            draw_panel(area, &panel, (lo - pad, hi + pad), bands, false)?;
        }
        Ok(())
    })?;
    save_png(out.as_ref(), &bytes)?;
    Ok(panels)
}

/// One chart: each method's band (filled), line and points, with a legend.
fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    panel: &Panel,
    (x0, x1): (f64, f64),
    bands: &[(String, Vec<BandPoint>)],
    steps: bool,
) -> Result<()> {
    let scale = panel.scale;
    // From 0 up to the highest band edge, rounded up to a tenth of a power of ten (a
    // percentage: to 10 points, at least 10, at most 100), so that low values stay readable.
    let top = bands
        .iter()
        .flat_map(|(_, b)| b.iter().map(|p| scale * p.high))
        .fold(0.0f64, f64::max);
    let y1 = if scale == 100.0 {
        ((top * 1.1 / 10.0).ceil() * 10.0).clamp(10.0, 100.0)
    } else {
        let step = 10f64.powf((top.max(1e-9) * 1.1).log10().floor()).max(1e-9);
        ((top * 1.1 / step).ceil() * step).max(step)
    };
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, -0.02 * y1..1.02 * y1)
        .map_err(plot_err)?;
    let fmt = |v: &f64| match steps {
        true => format_steps(*v),
        false => format!("{v:.2}"),
    };
    chart
        .configure_mesh()
        .x_desc(&panel.x_desc)
        .y_desc(panel.y_desc)
        .x_label_formatter(&fmt)
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(205, 205, 205))
        .draw()
        .map_err(plot_err)?;
    for (k, (name, pts)) in bands.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        let mut outline: Vec<(f64, f64)> = pts.iter().map(|p| (p.x, scale * p.high)).collect();
        outline.extend(pts.iter().rev().map(|p| (p.x, scale * p.low)));
        chart
            .draw_series(std::iter::once(Polygon::new(outline, c.mix(0.18).filled())))
            .map_err(plot_err)?;
        let runs = pts.first().map_or(0, |p| p.runs);
        let label = match runs {
            1 => format!("{name} (1 run, 95% interval)"),
            n => format!("{name} (mean of {n} runs, +- 1 sd)"),
        };
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.x, scale * p.mean)),
                c.stroke_width(2),
            ))
            .map_err(plot_err)?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
        chart
            .draw_series(
                pts.iter()
                    .map(|p| Circle::new((p.x, scale * p.mean), 3, c.filled())),
            )
            .map_err(plot_err)?;
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft, 15)?;
    Ok(())
}
