//! The results figure: average SR per axis, one bar per policy with its Wilson 95% interval,
//! and the paper's average as a black tick where the paper has the policy.

use std::sync::Once;

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::table::{AVERAGE, AXES, SrTable, display_name};

const SIZE: (u32, u32) = (960, 520);
const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
];

fn register_font() {
    static FONT: Once = Once::new();
    FONT.call_once(|| {
        // The bytes are a valid TTF shipped by the `dejavu` crate.
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .unwrap_or_else(|_| panic!("DejaVu Sans does not parse"));
    });
}

/// The chart as PNG bytes.
pub fn average_sr(table: &SrTable) -> Result<Vec<u8>> {
    register_font();
    let (w, h) = SIZE;
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    draw(table, &mut rgb).map_err(|e| anyhow!("drawing the SR chart: {e}"))?;
    let mut png_bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut png_bytes, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&rgb)?;
    Ok(png_bytes)
}

fn draw<'a>(table: &SrTable, rgb: &'a mut [u8]) -> Result<(), Box<dyn std::error::Error + 'a>> {
    let root = BitMapBackend::with_buffer(rgb, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Average success rate over the four tasks (Wilson 95% intervals; black ticks: paper)",
            ("sans-serif", 18),
        )
        .margin(16)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0f64..AXES.len() as f64, 0f64..105f64)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .y_labels(11)
        .y_label_formatter(&|v| format!("{v:.0}"))
        .light_line_style(WHITE)
        .y_desc("success rate (%)")
        .label_style(("sans-serif", 14))
        .draw()?;
    let n = table.policies.len().max(1) as f64;
    let width = 0.8 / n;
    for (pi, policy) in table.policies.iter().enumerate() {
        let color = COLORS[pi % COLORS.len()];
        let bars: Vec<(f64, &super::table::Entry)> = AXES
            .iter()
            .enumerate()
            .filter_map(|(ai, (axis, _))| {
                table.get(AVERAGE, axis, policy).map(|e| (ai as f64 + 0.1 + pi as f64 * width, e))
            })
            .collect();
        chart
            .draw_series(bars.iter().map(|&(x, e)| {
                Rectangle::new([(x, 0.0), (x + width * 0.9, 100.0 * e.sr())], color.filled())
            }))?
            .label(display_name(policy))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled()));
        chart.draw_series(bars.iter().map(|&(x, e)| {
            let (lo, hi) = e.interval();
            let mid = x + width * 0.45;
            PathElement::new(
                vec![(mid, 100.0 * lo), (mid, 100.0 * hi)],
                RGBColor(60, 60, 60).stroke_width(1),
            )
        }))?;
        let paper = chart.draw_series(bars.iter().filter_map(|&(x, e)| {
            e.paper.map(|p| {
                PathElement::new(vec![(x, p), (x + width * 0.9, p)], BLACK.stroke_width(3))
            })
        }))?;
        if pi == 0 {
            paper.label("paper").legend(|(x, y)| {
                PathElement::new(vec![(x, y), (x + 12, y)], BLACK.stroke_width(3))
            });
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;
    // Axis names under each group of bars.
    for (ai, (_, title)) in AXES.iter().enumerate() {
        let (px, py) = chart.backend_coord(&(ai as f64 + 0.5, 0.0));
        let style =
            TextStyle::from(("sans-serif", 16)).pos(plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Center,
                plotters::style::text_anchor::VPos::Top,
            ));
        root.draw(&Text::new(*title, (px, py + 8), style))?;
    }
    root.present()?;
    Ok(())
}
