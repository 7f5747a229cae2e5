//! Writing the inspection report: `report.html` (self-contained, pictures
//! embedded), `report.json` (every figure), the deviation-coloured cloud as
//! PLY, and the figures as PNG and SVG files.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use base64::Engine as _;

use super::Inspection;
use super::render::{colour_bar_svg, deviation_color, histogram_svg, render_map, standard_views};
use crate::io::write_atomically;

/// The report could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{}: cannot write the report: {source}", path.display())]
pub struct WriteReportError {
    /// The file that failed.
    pub path: PathBuf,
    /// Why.
    #[source]
    pub source: std::io::Error,
}

/// Files written, relative to the report directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReportFiles {
    /// All files, in writing order.
    pub files: Vec<String>,
}

/// Most points drawn in a colour map (an even subsample beyond).
const MAP_POINTS: usize = 600_000;

fn write_file(
    dir: &Path,
    name: &str,
    bytes: &[u8],
    files: &mut Vec<String>,
) -> Result<(), WriteReportError> {
    let path = dir.join(name);
    write_atomically(&path, |out| out.write_all(bytes))
        .map_err(|source| WriteReportError { path, source })?;
    files.push(name.to_string());
    Ok(())
}

/// Writes the report for `inspection` into `dir` (created if needed).
///
/// # Errors
/// When a file cannot be written; files already written stay.
pub fn write_report(
    dir: &Path,
    inspection: &Inspection,
    title: &str,
) -> Result<ReportFiles, WriteReportError> {
    std::fs::create_dir_all(dir).map_err(|source| WriteReportError {
        path: dir.to_path_buf(),
        source,
    })?;
    let report = &inspection.report;
    let tol = report.tolerance_mm;
    let range = 2.0 * tol;
    let mut files = Vec::new();
    let colors: Vec<[u8; 3]> = inspection
        .deviations_mm
        .iter()
        .map(|&d| deviation_color(d, range))
        .collect();
    // The deviation-coloured cloud.
    let ply = coloured_ply(&inspection.aligned, &inspection.deviations_mm, &colors);
    write_file(dir, "deviation.ply", &ply, &mut files)?;
    // Colour maps.
    let step = (inspection.aligned.len() / MAP_POINTS).max(1);
    let map_points: Vec<[f64; 3]> = inspection.aligned.iter().step_by(step).copied().collect();
    let map_colors: Vec<[u8; 3]> = colors.iter().step_by(step).copied().collect();
    let mut maps = Vec::new();
    for view in standard_views(inspection.axes) {
        let image = render_map(
            &inspection.design,
            &report.coverage.triangle_fraction,
            &map_points,
            &map_colors,
            &view,
            720,
            480,
        );
        let png = image.to_png().map_err(|e| WriteReportError {
            path: dir.join(format!("map_{}.png", view.name)),
            source: std::io::Error::other(e),
        })?;
        let name = format!("map_{}.png", view.name);
        write_file(dir, &name, &png, &mut files)?;
        maps.push((view.name, png));
    }
    let bar = colour_bar_svg(range, tol);
    write_file(dir, "colour_bar.svg", bar.as_bytes(), &mut files)?;
    let histogram = histogram_svg(&inspection.deviations_mm, tol, range);
    write_file(dir, "histogram.svg", histogram.as_bytes(), &mut files)?;
    // Every figure.
    let mut json = serde_json::to_value(report).map_err(|e| WriteReportError {
        path: dir.join("report.json"),
        source: std::io::Error::other(e),
    })?;
    if let Some(object) = json.as_object_mut() {
        object.insert("title".into(), title.into());
        let mut listed = files.clone();
        listed.extend(["report.json".to_string(), "report.html".to_string()]);
        object.insert("files".into(), listed.into());
    }
    let text = serde_json::to_string_pretty(&json).map_err(|e| WriteReportError {
        path: dir.join("report.json"),
        source: std::io::Error::other(e),
    })?;
    write_file(dir, "report.json", text.as_bytes(), &mut files)?;
    let html = html(inspection, title, &maps, &bar, &histogram);
    write_file(dir, "report.html", html.as_bytes(), &mut files)?;
    Ok(ReportFiles { files })
}

fn coloured_ply(points: &[[f64; 3]], deviations: &[f64], colors: &[[u8; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(points.len() * 35 + 300);
    let _ = write!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment mobiscan inspection: deviation in mm, design frame\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nproperty float deviation_mm\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    for ((p, &d), c) in points.iter().zip(deviations).zip(colors) {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        #[allow(clippy::cast_possible_truncation)]
        out.extend_from_slice(&(d as f32).to_le_bytes());
        out.extend_from_slice(c);
    }
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn html(
    inspection: &Inspection,
    title: &str,
    maps: &[(String, Vec<u8>)],
    bar: &str,
    histogram: &str,
) -> String {
    let r = &inspection.report;
    let d = &r.deviation_mm;
    let verdict = if r.pass {
        "<span class=\"pass\">PASS</span>"
    } else {
        "<span class=\"fail\">FAIL</span>"
    };
    let mut h = String::with_capacity(1 << 20);
    let _ = write!(
        h,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{t}</title><style>
body{{font-family:system-ui,sans-serif;margin:2em;color:#222;max-width:1500px}}
table{{border-collapse:collapse;margin:0.5em 0 1.5em}}td,th{{border:1px solid #ccc;padding:4px 10px;text-align:right}}th{{background:#f0f0f0}}td:first-child,th:first-child{{text-align:left}}
.pass{{background:#1a7f37;color:#fff;padding:2px 10px;border-radius:4px}}.fail{{background:#c62828;color:#fff;padding:2px 10px;border-radius:4px}}
.warn{{background:#fff4e5;border-left:4px solid #f0a020;padding:8px 12px;margin:6px 0}}
.maps{{display:grid;grid-template-columns:repeat(2,minmax(0,1fr));gap:12px}}figure{{margin:0}}figure img{{width:100%;border:1px solid #ddd}}
</style></head><body>
<h1>{t}</h1>
<p>Result: {verdict} &nbsp; Tolerance ±{tol} mm &nbsp; Rule: {rule}</p>",
        t = escape(title),
        tol = r.tolerance_mm,
        rule = escape(&r.pass_rule)
    );
    for w in &r.design_model.warnings {
        let _ = write!(h, "<div class=\"warn\">{}</div>", escape(w));
    }
    if r.coverage_fraction < 0.98 {
        let _ = write!(
            h,
            "<div class=\"warn\">Only {:.1} % of the design surface was measured; the rest (lilac in the maps) is not inspected.</div>",
            100.0 * r.coverage_fraction
        );
    }
    let _ = write!(
        h,
        "<h2>Deviation from design</h2><table><tr><th>figure</th><th>value</th></tr>
<tr><td>points</td><td>{}</td></tr><tr><td>mean</td><td>{:.4} mm</td></tr><tr><td>standard deviation</td><td>{:.4} mm</td></tr>
<tr><td>RMS</td><td>{:.4} mm</td></tr><tr><td>min / max</td><td>{:.4} / {:.4} mm</td></tr><tr><td>5th / 50th / 95th percentile</td><td>{:.4} / {:.4} / {:.4} mm</td></tr>
<tr><td>95th / 99.7th percentile of |deviation|</td><td>{:.4} / {:.4} mm</td></tr><tr><td>within tolerance</td><td>{:.2} %</td></tr>
<tr><td>design surface measured</td><td>{:.2} %</td></tr></table>",
        d.count, d.mean, d.stddev, d.rms, d.min, d.max, d.p5, d.p50, d.p95, d.abs_p95, d.abs_p997,
        100.0 * d.within_tolerance_fraction,
        100.0 * r.coverage_fraction
    );
    h.push_str("<h2>Colour maps</h2><div>");
    h.push_str(bar);
    h.push_str("</div><div class=\"maps\">");
    for (name, png) in maps {
        let b64 = base64::engine::general_purpose::STANDARD.encode(png);
        let _ = write!(
            h,
            "<figure><img alt=\"deviation map, {name} view\" src=\"data:image/png;base64,{b64}\"><figcaption>{name} view</figcaption></figure>"
        );
    }
    h.push_str("</div><h2>Histogram</h2>");
    h.push_str(histogram);
    h.push_str("<h2>By section along the part</h2><table><tr><th>section</th><th>points</th><th>mean mm</th><th>σ mm</th><th>min mm</th><th>max mm</th><th>within tol.</th><th>measured</th><th>result</th></tr>");
    for region in &r.regions {
        let s = &region.deviation_mm;
        let result = if s.count == 0 {
            "not measured".to_string()
        } else if region.pass {
            "pass".into()
        } else {
            "<b>fail</b>".into()
        };
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{}</td><td>{:.4}</td><td>{:.4}</td><td>{:.4}</td><td>{:.4}</td><td>{:.2} %</td><td>{:.1} %</td><td>{result}</td></tr>",
            escape(&region.name),
            s.count,
            s.mean,
            s.stddev,
            s.min,
            s.max,
            100.0 * s.within_tolerance_fraction,
            100.0 * region.coverage_fraction
        );
    }
    let f = &r.fit;
    let _ = write!(
        h,
        "</table><h2>Best fit</h2><table><tr><td>residual RMS</td><td>{:.4} mm</td></tr><tr><td>points used</td><td>{:.2} %</td></tr><tr><td>iterations</td><td>{}{}</td></tr><tr><td>conditioning</td><td>{:.2e}</td></tr></table>",
        f.rms_mm,
        100.0 * f.inlier_fraction,
        f.iterations,
        if f.converged { "" } else { " (not converged)" },
        f.conditioning
    );
    h.push_str("<pre>cad_from_cloud =\n");
    for row in &f.cad_from_cloud {
        let _ = writeln!(
            h,
            "  {:>14.9} {:>14.9} {:>14.9} {:>14.9}",
            row[0], row[1], row[2], row[3]
        );
    }
    let _ = write!(
        h,
        "</pre><p>Design model: {} triangles, {:.4} {}². Point spacing {:.4} {u}. Every figure is also in <code>report.json</code>.</p>",
        r.design_model.triangles,
        r.design_model.area,
        r.units.symbol(),
        r.point_spacing,
        u = r.units.symbol()
    );
    // Lets a headless browser confirm that every picture decoded.
    h.push_str("<script>window.addEventListener('load',function(){var im=document.images,ok=0;for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}document.body.setAttribute('data-images-loaded',ok+'/'+im.length);});</script>");
    h.push_str("</body></html>");
    h
}
