//! Figures of normalized score (or return) vs drop rate, one line per method with its 95%
//! confidence band, titled by task and dataset: the layout of the D3D paper's Fig. 4 (one
//! chart) and Fig. 5 (a grid of them), drawn to PNG or SVG (plotters) with an embedded font,
//! written atomically.

use std::path::Path;

use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use plotters::style::text_anchor;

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

/// One panel of a grid figure: a task and dataset's lines under its title.
pub struct Panel {
    pub title: String,
    pub series: Vec<Series>,
}

/// `order`, then every other series label of `panels` in the order they first appear: a
/// method's colour is its place here, the same in every panel.
fn palette<'a>(order: &[&'a str], panels: &'a [Panel]) -> Vec<&'a str> {
    let mut labels: Vec<&str> = order.to_vec();
    for s in panels.iter().flat_map(|p| p.series.iter()) {
        if !labels.contains(&s.label.as_str()) {
            labels.push(&s.label);
        }
    }
    labels
}

/// A grid's columns and rows for `n` panels in at most `cols` columns.
fn grid_shape(n: usize, cols: usize) -> (usize, usize) {
    let cols = n.clamp(1, cols.max(1));
    (cols, n.div_ceil(cols).max(1))
}

/// The colour of the label at `slot` of a palette.
fn color(slot: usize) -> RGBAColor {
    let (r, g, b) = COLORS[slot % COLORS.len()];
    RGBColor(r, g, b).to_rgba()
}

/// One chart of `series` in `area`, coloured by each label's place in `palette`, with its own
/// legend unless a grid draws one for all panels.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    series: &[Series],
    title: &str,
    raw: bool,
    palette: &[&str],
    legend: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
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
    let mut chart = ChartBuilder::on(area)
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
        let color = color(palette.iter().position(|l| *l == s.label).unwrap_or(i));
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
    if legend {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 16))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(())
}

/// A grid's title and, below it, one legend for all its panels, in one row.
fn draw_header<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    palette: &[&str],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e}");
    let (width, _) = area.dim_in_pixel();
    let title_style = TextStyle::from(("sans-serif", 30).into_font()).pos(text_anchor::Pos::new(
        text_anchor::HPos::Center,
        text_anchor::VPos::Top,
    ));
    area.draw(&Text::new(title, (width as i32 / 2, 8), title_style))
        .map_err(err)?;
    let style = TextStyle::from(("sans-serif", 18).into_font()).pos(text_anchor::Pos::new(
        text_anchor::HPos::Left,
        text_anchor::VPos::Center,
    ));
    // each entry: 28 px of line and gap, its text, 24 px to the next; the row centred
    let widths = palette
        .iter()
        .map(|l| {
            let (w, _) = area.estimate_text_size(l, &style).map_err(err)?;
            Ok(28 + w as i32 + 24)
        })
        .collect::<Result<Vec<i32>>>()?;
    let mut x = (width as i32 - widths.iter().sum::<i32>()).max(0) / 2;
    let y = 62;
    for (slot, (label, w)) in palette.iter().zip(&widths).enumerate() {
        area.draw(&PathElement::new(
            vec![(x, y), (x + 22, y)],
            color(slot).stroke_width(3),
        ))
        .map_err(err)?;
        area.draw(&Text::new(*label, (x + 28, y), style.clone()))
            .map_err(err)?;
        x += w;
    }
    Ok(())
}

/// What a figure file holds: one chart, or a grid of panels (in at most so many columns)
/// under a common title.
enum Drawing<'a> {
    One(&'a [Series], &'a str),
    Grid {
        panels: &'a [Panel],
        title: &'a str,
        cols: usize,
        order: &'a [&'a str],
    },
}

/// A single chart's size, a grid panel's, and the height of a grid's title and legend.
const CHART: (u32, u32) = (960, 640);
const PANEL: (u32, u32) = (640, 460);
const GRID_HEADER: u32 = 84;

impl Drawing<'_> {
    fn size(&self) -> (u32, u32) {
        match self {
            Drawing::One(..) => CHART,
            Drawing::Grid { panels, cols, .. } => {
                let (cols, rows) = grid_shape(panels.len(), *cols);
                (PANEL.0 * cols as u32, PANEL.1 * rows as u32 + GRID_HEADER)
            }
        }
    }

    fn render<DB: DrawingBackend>(
        &self,
        root: DrawingArea<DB, plotters::coord::Shift>,
        raw: bool,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        match self {
            Drawing::One(series, title) => {
                let labels: Vec<&str> = series.iter().map(|s| s.label.as_str()).collect();
                draw_panel(&root, series, title, raw, &labels, true)?;
            }
            Drawing::Grid {
                panels,
                title,
                cols,
                order,
            } => {
                let (top, body) = root.split_vertically(GRID_HEADER);
                let labels = palette(order, panels);
                draw_header(&top, title, &labels)?;
                let (cols, rows) = grid_shape(panels.len(), *cols);
                for (panel, area) in panels.iter().zip(body.split_evenly((rows, cols))) {
                    draw_panel(&area, &panel.series, &panel.title, raw, &labels, false)?;
                }
            }
        }
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    }
}

/// Draws `series` into `out` (the extension picks PNG or SVG), written to a temp file beside
/// it and renamed into place; `raw` labels the y axis "return" instead of "normalized score".
/// Errors name `--out FILE`.
pub fn write_figure(series: &[Series], title: &str, raw: bool, out: &Path) -> Result<()> {
    write_drawing(&Drawing::One(series, title), raw, out)
}

/// Draws `panels` row by row in at most `cols` columns under `title` and one legend into
/// `out`, as [`write_figure`] draws one chart; a method has one colour in every panel, and the
/// legend lists the labels of `order` first.
pub fn write_grid(
    panels: &[Panel],
    cols: usize,
    order: &[&str],
    title: &str,
    raw: bool,
    out: &Path,
) -> Result<()> {
    let grid = Drawing::Grid {
        panels,
        title,
        cols,
        order,
    };
    write_drawing(&grid, raw, out)
}

fn write_drawing(drawing: &Drawing, raw: bool, out: &Path) -> Result<()> {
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
    let size = drawing.size();
    match ext.as_deref() {
        Some("png") => drawing.render(
            BitMapBackend::new(tmp.path(), size).into_drawing_area(),
            raw,
        ),
        Some("svg") => drawing.render(SVGBackend::new(tmp.path(), size).into_drawing_area(), raw),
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

    fn labelled(label: &str) -> Series {
        Series {
            label: label.into(),
            points: vec![(0.0, 50.0, 5.0), (0.8, 20.0, 5.0)],
        }
    }

    /// A method keeps its colour across panels, whichever methods a panel lacks; the panels
    /// fill the columns row by row.
    #[test]
    fn grid_panels_share_colours_and_fill_three_columns() {
        let panels = [
            Panel {
                title: "door — expert".into(),
                series: vec![labelled("BC"), labelled("DeFog")],
            },
            Panel {
                title: "door — cloned".into(),
                series: vec![labelled("DT"), labelled("DeFog")],
            },
        ];
        assert_eq!(palette(&[], &panels), ["BC", "DeFog", "DT"]);
        assert_eq!(
            palette(&["DT", "CQL"], &panels),
            ["DT", "CQL", "BC", "DeFog"]
        );
        assert_eq!(grid_shape(1, 3), (1, 1));
        assert_eq!(grid_shape(2, 3), (2, 1));
        assert_eq!(grid_shape(6, 3), (3, 2));
        assert_eq!(grid_shape(7, 3), (3, 3));
        assert_eq!(grid_shape(4, 0), (1, 4));
        let dir = tempfile::tempdir().expect("tmp");
        let svg = dir.path().join("grid.svg");
        write_grid(&panels, 3, &[], "fig5", false, &svg).expect("svg");
        let text = std::fs::read_to_string(&svg).expect("read");
        for title in [
            "door — expert",
            "door — cloned",
            "fig5",
            "BC",
            "DeFog",
            "DT",
        ] {
            assert!(text.contains(title), "{title} missing");
        }
        let png = dir.path().join("grid.png");
        write_grid(&panels, 3, &[], "fig5", false, &png).expect("png");
        let bytes = std::fs::read(&png).expect("read");
        assert_eq!(&bytes[1..4], b"PNG");
        // width 2 × 640 and height 460 + the title and legend's band, in the PNG header
        let w = u32::from_be_bytes(bytes[16..20].try_into().expect("w"));
        let h = u32::from_be_bytes(bytes[20..24].try_into().expect("h"));
        assert_eq!((w, h), (1280, 544));
    }
}
