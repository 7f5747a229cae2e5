//! Pictures for the report: deviation colour maps from several views (a
//! small orthographic z-buffer renderer), the colour bar and the histogram.
//!
//! Colour maps draw the design surface in grey, the measured points on it in
//! their deviation colour on a fixed scale of ±2 tolerances (clamped beyond),
//! and design surface that was not measured in a distinct hatched lilac, so
//! that a gap in coverage can never be mistaken for a part in tolerance.

use std::fmt::Write as _;

use crate::mesh::{TriangleMesh, cross, dot, norm};

/// An RGB image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major RGB bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// Encodes the image as PNG.
    ///
    /// # Errors
    /// When the encoder fails (it writes to memory, so in practice never).
    pub fn to_png(&self) -> Result<Vec<u8>, png::EncodingError> {
        let mut out = Vec::new();
        {
            #[allow(clippy::cast_possible_truncation)]
            let mut encoder = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            encoder.set_color(png::ColorType::Rgb);
            encoder.set_depth(png::BitDepth::Eight);
            let mut writer = encoder.write_header()?;
            writer.write_image_data(&self.rgb)?;
        }
        Ok(out)
    }
}

/// A named view direction (from the part towards the eye) and up vector.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Caption.
    pub name: String,
    /// Direction from the part to the viewer.
    pub eye: [f64; 3],
    /// Up on the picture.
    pub up: [f64; 3],
}

/// Four views looking at a part whose main axes are `axes` (unit columns,
/// largest extent first): front, back, top and an oblique one.
pub fn standard_views(axes: [[f64; 3]; 3]) -> Vec<View> {
    let [a, b, c] = axes;
    let neg = |v: [f64; 3]| v.map(|x| -x);
    let mix = |u: [f64; 3], v: [f64; 3], w: [f64; 3]| {
        let s = [u[0] + v[0] + w[0], u[1] + v[1] + w[1], u[2] + v[2] + w[2]];
        let n = norm(s);
        s.map(|x| x / n)
    };
    vec![
        View {
            name: "front".into(),
            eye: c,
            up: b,
        },
        View {
            name: "back".into(),
            eye: neg(c),
            up: b,
        },
        View {
            name: "top".into(),
            eye: b,
            up: neg(c),
        },
        View {
            name: "oblique".into(),
            eye: mix(a, b, c),
            up: b,
        },
    ]
}

/// The deviation colour for `d` on the fixed scale ±`range` (blue below,
/// green at zero, red above).
pub fn deviation_color(d: f64, range: f64) -> [u8; 3] {
    let t = if range > 0.0 {
        (d / range).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    // Stops: -1 blue, -0.5 cyan, 0 green, 0.5 yellow, 1 red.
    let stops: [(f64, [f64; 3]); 5] = [
        (-1.0, [0.0, 0.0, 1.0]),
        (-0.5, [0.0, 0.8, 1.0]),
        (0.0, [0.0, 0.8, 0.0]),
        (0.5, [1.0, 0.9, 0.0]),
        (1.0, [1.0, 0.0, 0.0]),
    ];
    let mut c = stops[4].1;
    for w in stops.windows(2) {
        if t <= w[1].0 {
            let f = (t - w[0].0) / (w[1].0 - w[0].0);
            c = [0, 1, 2].map(|k| w[0].1[k] * (1.0 - f) + w[1].1[k] * f);
            break;
        }
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    c.map(|x| (x * 255.0).round().clamp(0.0, 255.0) as u8)
}

const BACKGROUND: [u8; 3] = [250, 250, 250];
const NOT_MEASURED: [u8; 3] = [200, 185, 225];

/// Renders `mesh` (grey; lilac where `measured_fraction` < 0.5) and the
/// coloured `points` (mesh frame) from `view`.
pub fn render_map(
    mesh: &TriangleMesh,
    measured_fraction: &[f32],
    points: &[[f64; 3]],
    colors: &[[u8; 3]],
    view: &View,
    width: usize,
    height: usize,
) -> Image {
    let forward = view.eye.map(|x| -x);
    let right = {
        let r = cross(forward, view.up);
        let n = norm(r);
        if n > 0.0 {
            r.map(|x| x / n)
        } else {
            [1.0, 0.0, 0.0]
        }
    };
    let up = cross(right, forward);
    let project = |p: [f64; 3]| (dot(p, right), dot(p, up), dot(p, view.eye));
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for v in mesh.vertices() {
        let (x, y, _) = project(*v);
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    #[allow(clippy::cast_precision_loss)]
    let scale =
        0.92 * ((width as f64) / (x1 - x0).max(1e-12)).min((height as f64) / (y1 - y0).max(1e-12));
    #[allow(clippy::cast_precision_loss)]
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    #[allow(clippy::cast_precision_loss)]
    let to_pixel = |x: f64, y: f64| {
        (
            (x - cx) * scale + width as f64 / 2.0,
            height as f64 / 2.0 - (y - cy) * scale,
        )
    };
    let mut rgb = vec![0u8; width * height * 3];
    for px in rgb.chunks_exact_mut(3) {
        px.copy_from_slice(&BACKGROUND);
    }
    let mut depth = vec![f64::NEG_INFINITY; width * height];
    // Triangles, flat shaded by their facing.
    for t in 0..mesh.triangles().len() {
        let corners = mesh.corners(t);
        let normal = mesh.triangle_normal(t);
        let light = 0.35 + 0.65 * dot(normal, view.eye).abs();
        let measured = measured_fraction.get(t).is_none_or(|&f| f >= 0.5);
        let base = if measured {
            [150.0, 150.0, 150.0]
        } else {
            [
                f64::from(NOT_MEASURED[0]),
                f64::from(NOT_MEASURED[1]),
                f64::from(NOT_MEASURED[2]),
            ]
        };
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let color = base.map(|c| (c * light).min(255.0) as u8);
        let p = corners.map(|c| {
            let (x, y, z) = project(c);
            let (u, v) = to_pixel(x, y);
            (u, v, z)
        });
        fill_triangle(&mut rgb, &mut depth, width, height, p, color, !measured);
    }
    // Points, as small squares slightly in front of the surface they lie on.
    let bias = 2.0 / scale;
    for (p, color) in points.iter().zip(colors) {
        let (x, y, z) = project(*p);
        let (u, v) = to_pixel(x, y);
        #[allow(clippy::cast_possible_truncation)]
        let (u, v) = (u.floor() as i64, v.floor() as i64);
        for dy in 0..2 {
            for dx in 0..2 {
                let (px, py) = (u + dx, v + dy);
                if px < 0 || py < 0 || px >= width as i64 || py >= height as i64 {
                    continue;
                }
                #[allow(clippy::cast_sign_loss, clippy::cast_possible_truncation)]
                let i = py as usize * width + px as usize;
                if z + bias >= depth[i] {
                    depth[i] = z + bias;
                    rgb[3 * i..3 * i + 3].copy_from_slice(color);
                }
            }
        }
    }
    Image { width, height, rgb }
}

#[allow(clippy::too_many_arguments)]
fn fill_triangle(
    rgb: &mut [u8],
    depth: &mut [f64],
    width: usize,
    height: usize,
    p: [(f64, f64, f64); 3],
    color: [u8; 3],
    hatch: bool,
) {
    let min_x = p
        .iter()
        .map(|q| q.0)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0);
    let max_x = p
        .iter()
        .map(|q| q.0)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil();
    let min_y = p
        .iter()
        .map(|q| q.1)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0);
    let max_y = p
        .iter()
        .map(|q| q.1)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil();
    #[allow(clippy::cast_precision_loss)]
    let (max_x, max_y) = (
        max_x.min(width as f64 - 1.0),
        max_y.min(height as f64 - 1.0),
    );
    let area = (p[1].0 - p[0].0) * (p[2].1 - p[0].1) - (p[2].0 - p[0].0) * (p[1].1 - p[0].1);
    if area.abs() < 1e-12 || min_x > max_x || min_y > max_y {
        return;
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let (x_range, y_range) = (
        min_x as usize..=max_x as usize,
        min_y as usize..=max_y as usize,
    );
    for y in y_range {
        for x in x_range.clone() {
            #[allow(clippy::cast_precision_loss)]
            let (fx, fy) = (x as f64 + 0.5, y as f64 + 0.5);
            let w0 = ((p[1].0 - fx) * (p[2].1 - fy) - (p[2].0 - fx) * (p[1].1 - fy)) / area;
            let w1 = ((p[2].0 - fx) * (p[0].1 - fy) - (p[0].0 - fx) * (p[2].1 - fy)) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let z = w0 * p[0].2 + w1 * p[1].2 + w2 * p[2].2;
            let i = y * width + x;
            if z > depth[i] {
                depth[i] = z;
                let stripe = hatch && (x + y) % 8 < 2;
                let c = if stripe { [150, 130, 190] } else { color };
                rgb[3 * i..3 * i + 3].copy_from_slice(&c);
            }
        }
    }
}

fn hex(c: [u8; 3]) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// The colour bar as SVG: ±`range` mm with the tolerance marked.
pub fn colour_bar_svg(range_mm: f64, tolerance_mm: f64) -> String {
    let (w, h) = (560.0, 64.0);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"11\">"
    );
    let steps = 112;
    for i in 0..steps {
        let t = f64::from(i) / f64::from(steps - 1) * 2.0 - 1.0;
        let x = 40.0 + f64::from(i) * 4.0;
        let _ = write!(
            svg,
            "<rect x=\"{x:.1}\" y=\"8\" width=\"4.2\" height=\"20\" fill=\"{}\"/>",
            hex(deviation_color(t * range_mm, range_mm))
        );
    }
    for (value, label) in [
        (-range_mm, format!("≤ −{range_mm:.3}")),
        (-tolerance_mm, format!("−{tolerance_mm:.3}")),
        (0.0, "0".to_string()),
        (tolerance_mm, format!("+{tolerance_mm:.3}")),
        (range_mm, format!("≥ +{range_mm:.3}")),
    ] {
        let x = 40.0 + (value / range_mm + 1.0) / 2.0 * 448.0;
        let _ = write!(
            svg,
            "<line x1=\"{x:.1}\" y1=\"6\" x2=\"{x:.1}\" y2=\"32\" stroke=\"#222\"/><text x=\"{x:.1}\" y=\"46\" text-anchor=\"middle\">{label}</text>"
        );
    }
    let _ = write!(
        svg,
        "<text x=\"{:.1}\" y=\"60\" text-anchor=\"middle\">deviation from design, mm (outside material +)</text>",
        40.0 + 224.0
    );
    let _ = write!(
        svg,
        "<rect x=\"500\" y=\"8\" width=\"20\" height=\"20\" fill=\"{}\" stroke=\"#999\"/><text x=\"524\" y=\"22\" font-size=\"9\">not</text><text x=\"524\" y=\"32\" font-size=\"9\">measured</text>",
        hex(NOT_MEASURED)
    );
    svg.push_str("</svg>");
    svg
}

/// A histogram of deviations (mm) as SVG, bars coloured on the same scale,
/// tolerance limits drawn; values beyond ±3 tolerances gathered at the ends.
pub fn histogram_svg(deviations_mm: &[f64], tolerance_mm: f64, range_mm: f64) -> String {
    let bins = 60usize;
    let limit = 3.0 * tolerance_mm;
    let mut counts = vec![0usize; bins];
    for &d in deviations_mm {
        #[allow(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            clippy::cast_precision_loss
        )]
        let i = (((d + limit) / (2.0 * limit)) * bins as f64)
            .floor()
            .clamp(0.0, (bins - 1) as f64) as usize;
        counts[i] += 1;
    }
    let max = counts.iter().copied().max().unwrap_or(1).max(1);
    let (w, h, left, bottom) = (600.0, 260.0, 50.0, 40.0);
    let plot_w = w - left - 10.0;
    let plot_h = h - bottom - 10.0;
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"11\">"
    );
    #[allow(clippy::cast_precision_loss)]
    let bar_w = plot_w / bins as f64;
    for (i, &c) in counts.iter().enumerate() {
        #[allow(clippy::cast_precision_loss)]
        let (x, center) = (
            left + i as f64 * bar_w,
            -limit + (i as f64 + 0.5) * 2.0 * limit / bins as f64,
        );
        #[allow(clippy::cast_precision_loss)]
        let bh = c as f64 / max as f64 * plot_h;
        let _ = write!(
            svg,
            "<rect x=\"{x:.2}\" y=\"{:.2}\" width=\"{:.2}\" height=\"{bh:.2}\" fill=\"{}\"/>",
            10.0 + plot_h - bh,
            bar_w * 0.95,
            hex(deviation_color(center, range_mm))
        );
    }
    for t in [-tolerance_mm, tolerance_mm] {
        let x = left + (t + limit) / (2.0 * limit) * plot_w;
        let _ = write!(
            svg,
            "<line x1=\"{x:.1}\" y1=\"10\" x2=\"{x:.1}\" y2=\"{:.1}\" stroke=\"#c00\" stroke-dasharray=\"4 3\"/>",
            10.0 + plot_h
        );
    }
    for i in -3i32..=3 {
        let v = f64::from(i) * tolerance_mm;
        let x = left + (v + limit) / (2.0 * limit) * plot_w;
        let _ = write!(
            svg,
            "<text x=\"{x:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{v:.3}</text>",
            h - bottom + 16.0
        );
    }
    let _ = write!(
        svg,
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">deviation, mm (ends gather values beyond ±3 tolerances)</text>",
        left + plot_w / 2.0,
        h - 6.0
    );
    let _ = write!(
        svg,
        "<text x=\"12\" y=\"{:.1}\" transform=\"rotate(-90 12 {:.1})\" text-anchor=\"middle\">points</text><text x=\"{:.1}\" y=\"22\" text-anchor=\"end\">max {max}</text>",
        10.0 + plot_h / 2.0,
        10.0 + plot_h / 2.0,
        w - 12.0
    );
    let _ = write!(
        svg,
        "<line x1=\"{left}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#222\"/>",
        10.0 + plot_h,
        left + plot_w,
        10.0 + plot_h
    );
    svg.push_str("</svg>");
    svg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_follow_the_fixed_scale() {
        assert_eq!(deviation_color(0.0, 1.0), [0, 204, 0]);
        assert_eq!(deviation_color(5.0, 1.0), [255, 0, 0]);
        assert_eq!(deviation_color(-5.0, 1.0), [0, 0, 255]);
    }

    #[test]
    fn a_rendered_map_shows_the_points_and_encodes() {
        let square = TriangleMesh::try_new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .unwrap();
        let view = View {
            name: "top".into(),
            eye: [0.0, 0.0, 1.0],
            up: [0.0, 1.0, 0.0],
        };
        let points = vec![[0.5, 0.5, 0.0]];
        let img = render_map(&square, &[1.0, 0.0], &points, &[[255, 0, 0]], &view, 64, 64);
        assert!(img.rgb.chunks_exact(3).any(|p| p == [255, 0, 0]));
        assert!(
            img.rgb.chunks_exact(3).any(|p| p[2] > p[1] && p[0] > 100),
            "not-measured lilac drawn"
        );
        let png = img.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
}
