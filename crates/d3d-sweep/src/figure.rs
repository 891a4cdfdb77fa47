//! Figures of normalized score (or return) vs drop rate, one line per method with its 95%
//! confidence band, titled by task and dataset: the layout of the D3D paper's Fig. 4, drawn
//! to PNG or SVG (plotters) with an embedded font, written atomically.

use std::path::Path;

use anyhow::{bail, Context, Result};
use plotters::prelude::*;

/// DejaVu Sans (free license), embedded so figures render the same everywhere.
static FONT: &[u8] = include_bytes!(env!("D3D_FONT"));

/// One line of the figure: (drop rate, mean, CI half-width) sorted by drop rate.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64, f64)>,
}

/// Line colours, one per method in order (Tableau 10: distinct, colour-blind friendly).
const COLORS: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// The y axis of a figure, before padding: every mean, and the confidence bands as far as half
/// the means' spread beyond them (at least 5% of the largest |mean|, and 1). `true` when a band
/// reaches further and is cut at the axis. A Student-t band over two or three seeds (t = 12.7
/// and 4.3) can be ten times the spread of the means, and an axis fitted to it flattens the
/// lines that are the figure's point (results/fig4 with two seeds of each method: bands from
/// −300 to 440 around means of 3 to 95).
fn y_range(series: &[Series]) -> (f64, f64, bool) {
    let (mut mlo, mut mhi, mut blo, mut bhi, mut biggest) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        0.0f64,
    );
    for (_, m, c) in series.iter().flat_map(|s| s.points.iter()) {
        mlo = mlo.min(*m);
        mhi = mhi.max(*m);
        blo = blo.min(m - c);
        bhi = bhi.max(m + c);
        biggest = biggest.max(m.abs());
    }
    let reach = ((mhi - mlo) * 0.5).max(biggest * 0.05).max(1.0);
    let (lo, hi) = (blo.max(mlo - reach), bhi.min(mhi + reach));
    (lo, hi, lo > blo || hi < bhi)
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    series: &[Series],
    title: &str,
    raw: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (lo, hi, cut) = y_range(series);
    let pad = ((hi - lo) * 0.08).max(1.0);
    let (lo, hi) = (lo - pad, hi + pad);
    let y_desc = match (raw, cut) {
        (true, false) => "return",
        (true, true) => "return (bands cut at the axis)",
        (false, false) => "normalized score",
        (false, true) => "normalized score (bands cut at the axis)",
    };
    let xmax = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .fold(0.0f64, f64::max)
        .max(0.1);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 26))
        .margin(18)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d(0.0..xmax * 1.02, lo..hi)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("drop rate μ")
        .y_desc(y_desc)
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for (i, s) in series.iter().enumerate() {
        let (r, g, b) = COLORS[i % COLORS.len()];
        let color = RGBColor(r, g, b).to_rgba();
        let upper: Vec<(f64, f64)> = s
            .points
            .iter()
            .map(|(x, m, c)| (*x, (m + c).min(hi)))
            .collect();
        let mut band: Vec<(f64, f64)> = s
            .points
            .iter()
            .map(|(x, m, c)| (*x, (m - c).max(lo)))
            .collect();
        band.extend(upper.iter().rev());
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                color.mix(0.18).filled(),
            )))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        chart
            .draw_series(LineSeries::new(
                s.points.iter().map(|(x, m, _)| (*x, *m)),
                color.stroke_width(3),
            ))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(s.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(3))
            });
        chart
            .draw_series(
                s.points
                    .iter()
                    .map(|(x, m, _)| Circle::new((*x, *m), 4, color.filled())),
            )
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

/// Draws `series` into `out` (the extension picks PNG or SVG), written to a temp file beside
/// it and renamed into place; `raw` labels the y axis "return" instead of "normalized score".
/// Errors name `--out FILE`.
pub fn write_figure(series: &[Series], title: &str, raw: bool, out: &Path) -> Result<()> {
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("the embedded font is not a valid TrueType file"))?;
    let o = out.display().to_string();
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if !matches!(ext.as_deref(), Some("png" | "svg")) {
        bail!("--out {o}: the extension must be .png or .svg");
    }
    // drawn into a temp file, then renamed over the target (or copied into a FIFO)
    let target = d3d_core::fsx::Output::new(out).with_context(|| format!("--out {o}"))?;
    let tmp = target
        .temp(".tmp", &format!(".{}", ext.clone().unwrap_or_default()))
        .with_context(|| format!("--out {o}"))?;
    let size = (960, 640);
    match ext.as_deref() {
        Some("png") => draw(
            BitMapBackend::new(tmp.path(), size).into_drawing_area(),
            series,
            title,
            raw,
        ),
        Some("svg") => draw(
            SVGBackend::new(tmp.path(), size).into_drawing_area(),
            series,
            title,
            raw,
        ),
        _ => bail!("--out {o}: the extension must be .png or .svg"),
    }
    .with_context(|| format!("--out {o}"))?;
    target.commit(tmp).with_context(|| format!("--out {o}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(points: &[(f64, f64, f64)]) -> Series {
        Series {
            label: "m".into(),
            points: points.to_vec(),
        }
    }

    /// Bands within reach of the means are shown whole; a two-seed Student-t band ten times
    /// wider than the means' spread is cut at half that spread beyond them.
    #[test]
    fn the_axis_fits_the_means_and_cuts_wild_bands() {
        let narrow = [series(&[
            (0.0, 90.0, 5.0),
            (0.4, 40.0, 8.0),
            (0.8, 10.0, 3.0),
        ])];
        assert_eq!(y_range(&narrow), (7.0, 95.0, false));
        let wide = [
            series(&[(0.0, 95.0, 1.0), (0.8, 2.0, 1.0)]),
            series(&[(0.0, 66.0, 373.0), (0.8, 3.0, 5.0)]),
        ];
        let (lo, hi, cut) = y_range(&wide);
        assert!(cut);
        assert!((lo - (2.0 - 46.5)).abs() < 1e-9, "{lo}");
        assert!((hi - (95.0 + 46.5)).abs() < 1e-9, "{hi}");
        // one point without a band: just that point (`draw` pads the axis)
        let (lo, hi, cut) = y_range(&[series(&[(0.0, 0.0, 0.0)])]);
        assert_eq!((lo, hi, cut), (0.0, 0.0, false));
    }
}
