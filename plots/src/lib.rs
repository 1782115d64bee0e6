//! PNG plots (plotters): training loss and validation MPJPE per epoch, MPJPE per
//! future frame for compared models, and the paper's Fig. 4 and Fig. 5.
//!
//! Text is drawn with DejaVu Sans embedded in the binary (`fonts/`, under the
//! Bitstream Vera licence), so a figure needs no system font and looks the same
//! on every machine.

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use std::path::Path;

/// Labels are drawn at 18 px.
const LABEL_FONT: (&str, u32) = ("sans-serif", 18);

/// DejaVu Sans (Bitstream Vera licence, `fonts/DejaVuSans-LICENSE.txt`).
const FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Makes the embedded font plotters' "sans-serif", once per process.
fn register_font() -> anyhow::Result<()> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    anyhow::ensure!(ok, "the embedded font cannot be read");
    Ok(())
}

const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
];

fn range_of(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    ((lo - pad).max(0.0), hi + pad)
}

fn plot_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the plot: {e}")
}

/// The text chunk that marks a PNG as one of ours, so that a rerun may replace it.
const SOFTWARE: (&str, &str) = ("Software", "neft");

/// Whether `path` is a PNG that this program wrote (it carries [`SOFTWARE`]).
pub fn is_own_png(path: &Path) -> bool {
    let Ok(f) = std::fs::File::open(path) else {
        return false;
    };
    let Ok(reader) = png::Decoder::new(std::io::BufReader::new(f)).read_info() else {
        return false;
    };
    reader
        .info()
        .uncompressed_latin1_text
        .iter()
        .any(|t| t.keyword == SOFTWARE.0 && t.text == SOFTWARE.1)
}

/// Draw a `width`×`height` plot on a white background with `draw`, and write it to
/// `path` with [`save_png`].
fn draw_png(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    register_font()?;
    let mut pixels = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        draw(&root)?;
        root.present().map_err(plot_err)?;
    }
    save_png(path, width, height, &pixels)
}

/// Write the RGB `pixels` to `path` as a PNG, atomically (a temporary sibling,
/// then a rename). An existing file is replaced only when it is a plot this
/// program wrote; anything else there is refused and left as it was.
fn save_png(path: &Path, width: u32, height: u32, pixels: &[u8]) -> anyhow::Result<()> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => anyhow::bail!(
            "{}: is a folder, not a plot file; nothing was changed",
            path.display()
        ),
        Ok(_) if !is_own_png(path) => anyhow::bail!(
            "{}: exists and is not a plot written by neft; nothing was changed (choose another path, or move it away yourself)",
            path.display()
        ),
        _ => {}
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "plot.png".into());
    let tmp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let written = (|| -> anyhow::Result<()> {
        let file = std::fs::File::create(&tmp)?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.add_text_chunk(SOFTWARE.0.into(), SOFTWARE.1.into())?;
        let mut w = enc.write_header()?;
        w.write_image_data(pixels)?;
        w.finish()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("writing {}", path.display())));
    }
    Ok(())
}

/// One line per series over `xs`, each labelled for the legend.
fn draw_lines<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    xs: &[f64],
    series: &[(String, Vec<f64>)],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    for (k, (label, ys)) in series.iter().enumerate() {
        let (c, dashed) = line_style(k);
        let points = xs.iter().copied().zip(ys.iter().copied());
        let drawn = if dashed {
            chart.draw_series(DashedLineSeries::new(points, 8, 4, c.stroke_width(2)))
        } else {
            chart.draw_series(LineSeries::new(points, c.stroke_width(2)))
        };
        // The legend's sample: one stroke, or two with a gap for a dashed line.
        let second = if dashed { 12 } else { 8 };
        drawn
            .map_err(plot_err)?
            .label(label.clone())
            .legend(move |(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(0, 0), (8, 0)], c.stroke_width(2))
                    + PathElement::new(vec![(second, 0), (20, 0)], c.stroke_width(2))
            });
    }
    Ok(())
}

/// The colour of series `k`, and whether it is dashed: the palette's ten colours
/// solid, then the same ten dashed, so up to twenty series are told apart (a
/// figure with eleven groups drew two of them in one colour).
fn line_style(k: usize) -> (RGBColor, bool) {
    (COLORS[k % COLORS.len()], (k / COLORS.len()) % 2 == 1)
}

/// The legend box, at `position`.
fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    position: SeriesLabelPosition,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .label_font(LABEL_FONT)
        .position(position)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)
}

/// Training loss and validation MPJPE (mm) per epoch.
pub fn training_curves(
    path: &Path,
    name: &str,
    train_loss: &[f64],
    val_mpjpe: &[f64],
) -> anyhow::Result<()> {
    draw_png(path, (800, 500), |root| {
        let n = train_loss.len().max(1);
        let (lo, hi) = range_of(train_loss.iter().chain(val_mpjpe).copied());
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{name}: training loss and validation MPJPE"),
                ("sans-serif", 22),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(1f64..(n as f64).max(2.0), lo..hi)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc("mm")
            .label_style(LABEL_FONT)
            .axis_desc_style(LABEL_FONT)
            .draw()
            .map_err(plot_err)?;
        for (k, (label, ys)) in [
            ("train loss (mean per-joint L2)", train_loss),
            ("validation MPJPE (S11)", val_mpjpe),
        ]
        .into_iter()
        .enumerate()
        {
            let c = COLORS[k];
            chart
                .draw_series(LineSeries::new(
                    ys.iter().enumerate().map(|(i, &y)| ((i + 1) as f64, y)),
                    c.stroke_width(2),
                ))
                .map_err(plot_err)?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
            chart
                .draw_series(
                    ys.iter()
                        .enumerate()
                        .map(|(i, &y)| Circle::new(((i + 1) as f64, y), 3, c.filled())),
                )
                .map_err(plot_err)?;
        }
        chart
            .configure_series_labels()
            .label_font(LABEL_FONT)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        Ok(())
    })
}

/// MPJPE (mm) per future frame (ms) for several models.
pub fn mpjpe_per_frame(
    path: &Path,
    title: &str,
    frames_ms: &[f64],
    series: &[(String, Vec<f64>)],
) -> anyhow::Result<()> {
    draw_png(path, (800, 500), |root| {
        let (lo, hi) = range_of(series.iter().flat_map(|(_, v)| v.iter().copied()));
        let x0 = frames_ms.first().copied().unwrap_or(0.0);
        let x1 = frames_ms.last().copied().unwrap_or(1.0).max(x0 + 1.0);
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, lo.min(0.0)..hi)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("future time (ms)")
            .y_desc("MPJPE (mm)")
            .label_style(LABEL_FONT)
            .axis_desc_style(LABEL_FONT)
            .draw()
            .map_err(plot_err)?;
        draw_lines(&mut chart, frames_ms, series)?;
        draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        Ok(())
    })
}

/// One curve per model on two panels: training loss (left) and validation MPJPE
/// (right) per epoch, as the paper's Fig. 4.
pub fn training_comparison(
    path: &Path,
    series: &[(String, Vec<f64>, Vec<f64>)],
) -> anyhow::Result<()> {
    draw_png(path, (1400, 560), |root| {
        let panels = root.split_evenly((1, 2));
        for (p, (area, title)) in panels
            .iter()
            .zip([
                "training loss (mean per-joint L2, mm)",
                "validation MPJPE (S11, mm)",
            ])
            .enumerate()
        {
            let pick =
                |s: &(String, Vec<f64>, Vec<f64>)| if p == 0 { s.1.clone() } else { s.2.clone() };
            let n = series
                .iter()
                .map(|s| pick(s).len())
                .max()
                .unwrap_or(1)
                .max(2);
            let (lo, hi) = range_of(series.iter().flat_map(|s| pick(s).into_iter()));
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(1f64..n as f64, lo..hi)
                .map_err(plot_err)?;
            chart
                .configure_mesh()
                .x_desc("epoch")
                .y_desc("mm")
                .label_style(LABEL_FONT)
                .axis_desc_style(LABEL_FONT)
                .draw()
                .map_err(plot_err)?;
            let ys: Vec<(String, Vec<f64>)> =
                series.iter().map(|s| (s.0.clone(), pick(s))).collect();
            let xs: Vec<f64> = (1..=n).map(|e| e as f64).collect();
            draw_lines(&mut chart, &xs, &ys)?;
            draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
        Ok(())
    })
}

/// MPJPE (mm) against the gait phase of the first predicted frame, one curve per
/// model, with the foot placements marked as vertical lines (the paper's Fig. 5).
pub fn mpjpe_by_phase(
    path: &Path,
    title: &str,
    bin_centres: &[f64],
    series: &[(String, Vec<f64>)],
    placements: &[(String, f64)],
) -> anyhow::Result<()> {
    const HEIGHT: u32 = 560;
    draw_png(path, (1000, HEIGHT), |root| {
        let (lo, hi) = range_of(series.iter().flat_map(|(_, v)| v.iter().copied()));
        // Room below the curves for the legend (about 22 px a series in a plot area
        // about 130 px shorter than the image), so that it hides none of them.
        let legend = ((series.len() as f64 * 22.0 + 16.0) / (HEIGHT as f64 - 130.0)).min(0.6);
        let lo = lo - (hi - lo) * legend / (1.0 - legend);
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..1f64, lo..hi)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("gait phase of the first predicted frame (0 = right-foot placement)")
            .y_desc("MPJPE, mean over 400 ms (mm)")
            .label_style(LABEL_FONT)
            .axis_desc_style(LABEL_FONT)
            .draw()
            .map_err(plot_err)?;
        for (label, x) in placements {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(*x, lo), (*x, hi)],
                    BLACK.mix(0.5).stroke_width(1),
                )))
                .map_err(plot_err)?;
            chart
                .draw_series(std::iter::once(Text::new(
                    label.clone(),
                    ((*x + 0.01).min(0.8), hi - (hi - lo) * 0.04),
                    LABEL_FONT,
                )))
                .map_err(plot_err)?;
        }
        draw_lines(&mut chart, bin_centres, series)?;
        draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dark_pixels(path: &Path) -> usize {
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf[..info.buffer_size()]
            .chunks(3)
            .filter(|p| p.iter().all(|&c| c < 64))
            .count()
    }

    /// Twenty series get twenty different strokes.
    #[test]
    fn twenty_series_are_told_apart() {
        let styles: Vec<_> = (0..20)
            .map(|k| {
                let (c, dashed) = super::line_style(k);
                (c.0, c.1, c.2, dashed)
            })
            .collect();
        for (i, a) in styles.iter().enumerate() {
            assert!(!styles[i + 1..].contains(a), "series {i} repeats {a:?}");
        }
    }

    /// The embedded font draws text (no system font is looked up): a longer
    /// title darkens more pixels. The figure is marked as ours, replaced by a
    /// rerun, and a file of someone else's at its path is refused and kept.
    #[test]
    fn figures_draw_text_with_the_embedded_font_and_keep_foreign_files() {
        let dir = tempfile::tempdir().unwrap();
        let (short, long) = (dir.path().join("short.png"), dir.path().join("long.png"));
        let series = [("1w".to_string(), vec![10.0, 20.0, 30.0])];
        mpjpe_per_frame(&short, "M", &[40.0, 80.0, 120.0], &series).unwrap();
        mpjpe_per_frame(
            &long,
            "MPJPE per future frame, MPJPE",
            &[40.0, 80.0, 120.0],
            &series,
        )
        .unwrap();
        assert!(is_own_png(&short) && is_own_png(&long));
        assert!(dark_pixels(&long) > dark_pixels(&short) + 200);
        training_curves(&short, "1w", &[3.0, 2.0], &[4.0, 3.0]).unwrap();
        let theirs = dir.path().join("theirs.png");
        std::fs::write(&theirs, "my picture").unwrap();
        let err = training_curves(&theirs, "1w", &[3.0, 2.0], &[4.0, 3.0]).unwrap_err();
        assert!(
            err.to_string().contains("is not a plot written by neft"),
            "{err}"
        );
        assert_eq!(std::fs::read_to_string(&theirs).unwrap(), "my picture");
    }
}
