//! `dexopt report`: plots (SVG, written by hand: no plotting dependency) and CSV tables of one
//! evaluation (convergence curves, per-triangle coverage maps) and of one stored run (the
//! optimiser's trajectory).
//!
//! Every function here is pure: it takes the data and returns the file's text, so tests can
//! check the figures' contents and the binary only writes files.

use std::fmt::Write as _;

use dexopt_common::icosphere::icosphere;
use dexopt_worker::Evaluation;

use crate::export::RunExport;

/// Chart size and margins (px).
const W: f64 = 720.0;
const H: f64 = 440.0;
const LEFT: f64 = 72.0;
/// Wide enough for the legend, which stands right of the plot so that it never hides data.
const RIGHT: f64 = 176.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 56.0;

/// Series colours (left arm / d1, right arm / d2, d3).
const COLOURS: [&str; 3] = ["#1f77b4", "#d62728", "#2ca02c"];

/// One plotted series: a polyline, or dots.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: &'static str,
    pub dots: bool,
}

/// A report's files: name and contents.
pub type Files = Vec<(String, String)>;

/// Escapes text for SVG/XML.
fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// About five round tick values covering `[lo, hi]`, and their spacing.
pub fn ticks(lo: f64, hi: f64) -> (Vec<f64>, f64) {
    let raw = (hi - lo) / 5.0;
    if !(lo.is_finite() && hi.is_finite() && raw.is_finite() && raw > f64::MIN_POSITIVE) {
        return (vec![lo], 1.0);
    }
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    if !(step.is_finite() && step > 0.0) {
        return (vec![lo], 1.0);
    }
    let first = (lo / step).ceil() as i64;
    let last = ((hi / step).floor() as i64).min(first + 20);
    ((first..=last).map(|i| i as f64 * step).collect(), step)
}

/// The colour bar's top to three decimals (a coverage fraction such as 289/671 has no
/// short exact decimal, and the label has ~50 px beside the bar).
fn format_scale(v: f64) -> String {
    if v >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// A tick label with as many decimals as the spacing needs (integers plainly, however large).
fn fmt_tick(v: f64, step: f64) -> String {
    // A whole spacing needs no decimals; 2.5 (from `ticks`' 2.5 x 10^n) needs one.
    let decimals = if step >= 1.0 && step.fract() == 0.0 {
        0
    } else {
        // 0.25 -> 2, 0.2 -> 1, 0.00025 -> 5.
        let mut d = (-step.log10().floor()) as usize;
        while d < 12
            && ((step * 10f64.powi(d as i32)).round() - step * 10f64.powi(d as i32)).abs() > 1e-6
        {
            d += 1;
        }
        d
    };
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_string()
    } else {
        s
    }
}

/// A line/dot chart of `series` with axes, ticks, labels and a legend. The y axis starts at 0
/// when every value is non-negative.
pub fn line_chart(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let all = || series.iter().flat_map(|s| s.points.iter());
    let finite = |v: f64| v.is_finite();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, 0.0f64);
    let mut any = false;
    for &(x, y) in all() {
        if finite(x) && finite(y) {
            any = true;
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !any {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    y1 += 0.05 * (y1 - y0);
    let (pw, ph) = (W - LEFT - RIGHT, H - TOP - BOTTOM);
    let sx = |x: f64| LEFT + (x - x0) / (x1 - x0) * pw;
    let sy = |y: f64| TOP + ph - (y - y0) / (y1 - y0) * ph;
    let mut o = String::new();
    let _ = writeln!(
        o,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(o, r#"<rect width="{W}" height="{H}" fill="white"/>"#);
    let _ = writeln!(
        o,
        r#"<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"#,
        W / 2.0,
        esc(title)
    );
    let (xt, xstep) = ticks(x0, x1);
    for t in xt {
        let x = sx(t);
        let _ = writeln!(
            o,
            r##"<line x1="{x:.1}" y1="{TOP}" x2="{x:.1}" y2="{:.1}" stroke="#e4e4e4"/><text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
            TOP + ph,
            TOP + ph + 18.0,
            fmt_tick(t, xstep)
        );
    }
    let (yt, ystep) = ticks(y0, y1);
    for t in yt {
        let y = sy(t);
        let _ = writeln!(
            o,
            r##"<line x1="{LEFT}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#e4e4e4"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
            LEFT + pw,
            LEFT - 6.0,
            y + 4.0,
            fmt_tick(t, ystep)
        );
    }
    let _ = writeln!(
        o,
        r#"<rect x="{LEFT}" y="{TOP}" width="{pw}" height="{ph}" fill="none" stroke="black"/>"#
    );
    let _ = writeln!(
        o,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
        LEFT + pw / 2.0,
        H - 14.0,
        esc(x_label)
    );
    let _ = writeln!(
        o,
        r#"<text transform="translate(18 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
        TOP + ph / 2.0,
        esc(y_label)
    );
    for (i, s) in series.iter().enumerate() {
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .filter(|(x, y)| finite(*x) && finite(*y))
            .map(|&(x, y)| (sx(x), sy(y)))
            .collect();
        // (A single point draws no line: it is drawn as a dot.)
        if s.dots || pts.len() < 2 {
            let _ = write!(o, r#"<g fill="{}" class="series">"#, s.color);
            for (x, y) in &pts {
                let _ = write!(o, r#"<circle cx="{x:.1}" cy="{y:.1}" r="2.5"/>"#);
            }
            let _ = writeln!(o, "</g>");
        } else {
            let path: Vec<String> = pts.iter().map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
            let _ = writeln!(
                o,
                r#"<polyline class="series" fill="none" stroke="{}" stroke-width="2" points="{}"/>"#,
                s.color,
                path.join(" ")
            );
        }
        let ly = TOP + 12.0 + 18.0 * i as f64;
        let lx = LEFT + pw + 12.0;
        let _ = writeln!(
            o,
            r#"<rect x="{lx:.1}" y="{:.1}" width="12" height="12" fill="{}"/><text x="{:.1}" y="{:.1}">{}</text>"#,
            ly - 10.0,
            s.color,
            lx + 18.0,
            ly,
            esc(&s.label)
        );
    }
    o.push_str("</svg>\n");
    o
}

/// The viridis colour map at `t` in `[0, 1]` (five stops, linearly interpolated).
pub fn viridis(t: f64) -> String {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let f = t * (STOPS.len() - 1) as f64;
    let i = (f.floor() as usize).min(STOPS.len() - 2);
    let u = f - i as f64;
    let c: Vec<u8> = (0..3)
        .map(|k| (STOPS[i][k] + u * (STOPS[i + 1][k] - STOPS[i][k])).round() as u8)
        .collect();
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// A scope-frame direction in the polar map: angle from the scope axis `+z` as the radius
/// (`radius` px at 180 degrees), azimuth as the angle.
fn project(d: [f64; 3], cx: f64, cy: f64, radius: f64) -> (f64, f64) {
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let theta = (d[2] / n).clamp(-1.0, 1.0).acos();
    let phi = d[1].atan2(d[0]);
    let r = theta / std::f64::consts::PI * radius;
    (cx + r * phi.cos(), cy - r * phi.sin())
}

/// The 320 direction triangles of one arm, coloured by the fraction of goal voxels reached
/// from each, in an azimuthal equidistant map about the scope axis (centre: straight ahead;
/// rings every 30 degrees; the rim is straight back). The colour scale runs from 0 to the
/// largest fraction (printed on the colour bar), so that small budgets still show structure.
pub fn coverage_map(title: &str, subtitle: &str, coverage: &[f64]) -> String {
    let ico = icosphere();
    let top = coverage
        .iter()
        .copied()
        .filter(|c| c.is_finite())
        .fold(0.0f64, f64::max);
    let scale = if top > 0.0 { top } else { 1.0 };
    let (cx, cy, radius) = (250.0, 270.0, 210.0);
    let mut o = String::new();
    let _ = writeln!(
        o,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="600" height="520" viewBox="0 0 600 520" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(o, r#"<rect width="600" height="520" fill="white"/>"#);
    let _ = writeln!(
        o,
        r#"<text x="300" y="22" text-anchor="middle" font-size="15">{}</text><text x="300" y="40" text-anchor="middle">{}</text>"#,
        esc(title),
        esc(subtitle)
    );
    let _ = writeln!(
        o,
        r#"<circle cx="{cx}" cy="{cy}" r="{radius}" fill="{}"/>"#,
        viridis(0.0)
    );
    // Each edge subdivided along the great circle, so the polygons follow the projection.
    const SUB: usize = 6;
    for (t, tri) in ico.triangles.iter().enumerate() {
        let v: Vec<[f64; 3]> = tri.iter().map(|&i| ico.vertices[i as usize]).collect();
        let mut dirs = Vec::with_capacity(3 * SUB);
        for e in 0..3 {
            let (a, b) = (v[e], v[(e + 1) % 3]);
            for k in 0..SUB {
                let u = k as f64 / SUB as f64;
                dirs.push([
                    a[0] + u * (b[0] - a[0]),
                    a[1] + u * (b[1] - a[1]),
                    a[2] + u * (b[2] - a[2]),
                ]);
            }
        }
        // Straight back (a vertex of the icosphere) is the whole rim, not one point of it:
        // it becomes the two rim points at its neighbours' azimuths.
        let n = dirs.len();
        let mut pts = Vec::with_capacity(n + 2);
        for (i, d) in dirs.iter().enumerate() {
            if d[0].hypot(d[1]) < 1e-9 * d[2].abs() && d[2] < 0.0 {
                for nb in [dirs[(i + n - 1) % n], dirs[(i + 1) % n]] {
                    let phi = nb[1].atan2(nb[0]);
                    pts.push((cx + radius * phi.cos(), cy - radius * phi.sin()));
                }
            } else {
                pts.push(project(*d, cx, cy, radius));
            }
        }
        let pts: Vec<String> = pts.iter().map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
        let c = coverage.get(t).copied().unwrap_or(0.0);
        let colour = viridis(c / scale);
        let _ = writeln!(
            o,
            r#"<polygon class="triangle" points="{}" fill="{colour}" stroke="{colour}" stroke-width="0.5"><title>triangle {t}: {:.3}</title></polygon>"#,
            pts.join(" "),
            c
        );
    }
    for deg in [30, 60, 90, 120, 150] {
        let r = f64::from(deg) / 180.0 * radius;
        let _ = writeln!(
            o,
            r#"<circle cx="{cx}" cy="{cy}" r="{r:.1}" fill="none" stroke="white" stroke-opacity="0.6" stroke-dasharray="3 3"/><text x="{:.1}" y="{:.1}" fill="white" font-size="10">{deg}&#176;</text>"#,
            cx + 3.0,
            cy - r + 11.0
        );
    }
    let _ = writeln!(
        o,
        r#"<text x="{cx}" y="{:.1}" text-anchor="middle" font-size="10">azimuth 0&#176; = scope +x; centre = straight ahead (+z)</text>"#,
        cy + radius + 20.0
    );
    // Colour bar.
    for i in 0..50 {
        let t = f64::from(i) / 49.0;
        let _ = writeln!(
            o,
            r#"<rect x="520" y="{:.1}" width="20" height="7" fill="{}"/>"#,
            470.0 - 7.0 * f64::from(i) - 7.0,
            viridis(t)
        );
    }
    let _ = writeln!(
        o,
        r#"<text x="546" y="470">0</text><text x="546" y="127">{}</text><text x="530" y="105" text-anchor="middle">fraction of goal voxels</text>"#,
        format_scale(scale)
    );
    o.push_str("</svg>\n");
    o
}

/// The report of one evaluation (`dexopt evaluate --json` output): convergence curves of both
/// arms (RVDSA and voxel coverage versus nodes), a coverage map per arm, and CSV tables.
pub fn evaluation_report(e: &Evaluation) -> Files {
    let name = |a: &dexopt_worker::result::ArmResult| format!("{:?}", a.arm).to_lowercase();
    let mut files = Files::new();
    let series = |f: fn(&dexopt_worker::result::ConvergencePoint) -> f64| -> Vec<Series> {
        e.arms
            .iter()
            .enumerate()
            .map(|(i, a)| Series {
                label: format!("{} arm", name(a)),
                points: a
                    .convergence
                    .iter()
                    .map(|p| (p.budget as f64, f(p)))
                    .collect(),
                color: COLOURS[i % COLOURS.len()],
                dots: false,
            })
            .collect()
    };
    let subject = format!(
        "design ({}, {}, {}) on {}",
        e.design[0], e.design[1], e.design[2], e.anatomy
    );
    files.push((
        "convergence.svg".into(),
        line_chart(
            &format!("RVDSA versus nodes: {subject}"),
            "nodes evaluated per arm",
            "RVDSA (sr)",
            &series(|p| p.rvdsa_sr),
        ),
    ));
    files.push((
        "voxel-coverage.svg".into(),
        line_chart(
            &format!("voxel coverage versus nodes: {subject}"),
            "nodes evaluated per arm",
            "fraction of goal voxels reached",
            &series(|p| p.voxel_coverage),
        ),
    ));
    let mut conv = String::from("arm,budget,rvdsa_sr,voxel_coverage,roadmap_nodes\n");
    let mut tri = String::from("arm,triangle,centre_x,centre_y,centre_z,area_sr,coverage\n");
    let ico = icosphere();
    for a in &e.arms {
        let arm = name(a);
        for p in &a.convergence {
            let _ = writeln!(
                conv,
                "{arm},{},{},{},{}",
                p.budget, p.rvdsa_sr, p.voxel_coverage, p.roadmap_nodes
            );
        }
        for (t, c) in a
            .triangle_coverage
            .iter()
            .enumerate()
            .take(ico.centres.len())
        {
            let (d, area) = (ico.centres[t], ico.areas[t]);
            let _ = writeln!(tri, "{arm},{t},{},{},{},{area},{c}", d[0], d[1], d[2]);
        }
        files.push((
            format!("coverage-{arm}.svg"),
            coverage_map(
                &format!(
                    "{arm} arm: RVDSA {:.4} sr, cone angle {:.1}\u{b0}",
                    a.rvdsa_sr, a.cone_angle_deg
                ),
                &format!("{subject}, {} nodes", a.nodes_evaluated),
                &a.triangle_coverage,
            ),
        ));
    }
    files.push(("convergence.csv".into(), conv));
    files.push(("triangles.csv".into(), tri));
    files
}

/// The report of one stored run: the objective of every candidate and the best so far per
/// iteration, the designs tried and the best design, the node budget, and a CSV table.
pub fn run_report(r: &RunExport) -> Files {
    let it = &r.iterations;
    let x = |i: &crate::export::IterationRow| i.iteration as f64;
    let mut files = Files::new();
    let title = |what: &str| format!("{what}: run {}", r.summary.run);
    let objective = match r.summary.settings["objective"].as_str() {
        Some("voxel") => "objective: voxel coverage (fraction)",
        _ => "objective: RVDSA (sr)",
    };
    files.push((
        "trajectory.svg".into(),
        line_chart(
            &title("objective per iteration"),
            "iteration",
            objective,
            &[
                Series {
                    label: "candidate (rejected)".into(),
                    points: it
                        .iter()
                        .filter(|i| !i.accepted)
                        .map(|i| (x(i), i.objective))
                        .collect(),
                    color: "#9e9e9e",
                    dots: true,
                },
                Series {
                    label: "candidate (accepted)".into(),
                    points: it
                        .iter()
                        .filter(|i| i.accepted)
                        .map(|i| (x(i), i.objective))
                        .collect(),
                    color: "#1f77b4",
                    dots: true,
                },
                Series {
                    label: "best so far".into(),
                    points: it.iter().map(|i| (x(i), i.best_objective)).collect(),
                    color: "#d62728",
                    dots: false,
                },
            ],
        ),
    ));
    // Dots for the designs tried, lines for the best so far; one colour per segment.
    let mut design_series = Vec::new();
    for (kind, dots) in [("tried", true), ("best", false)] {
        for k in 0..3 {
            design_series.push(Series {
                label: format!("d{} {kind}", k + 1),
                points: it
                    .iter()
                    .map(|i| (x(i), if dots { i.design[k] } else { i.best_design[k] }))
                    .collect(),
                color: COLOURS[k],
                dots,
            });
        }
    }
    files.push((
        "designs.svg".into(),
        line_chart(
            &title("designs per iteration"),
            "iteration",
            "segment length (mm)",
            &design_series,
        ),
    ));
    files.push((
        "budget.svg".into(),
        line_chart(
            &title("node budget per iteration"),
            "iteration",
            "nodes per arm",
            &[Series {
                label: "budget".into(),
                points: it.iter().map(|i| (x(i), i.budget as f64)).collect(),
                color: "#2ca02c",
                dots: false,
            }],
        ),
    ));
    let mut csv = String::from(
        "iteration,d1,d2,d3,objective,accepted,best_objective,best_d1,best_d2,best_d3,budget,temperature\n",
    );
    for i in it {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            i.iteration,
            i.design[0],
            i.design[1],
            i.design[2],
            i.objective,
            i.accepted,
            i.best_objective,
            i.best_design[0],
            i.best_design[1],
            i.best_design[2],
            i.budget,
            i.temperature
        );
    }
    files.push(("iterations.csv".into(), csv));
    files
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        let (t, step) = ticks(0.0, 1.0);
        assert_eq!(step, 0.2);
        let labels: Vec<String> = t.iter().map(|v| fmt_tick(*v, step)).collect();
        assert_eq!(labels, ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        let (t, step) = ticks(1000.0, 100_000.0);
        assert!(t.len() >= 4 && t.len() <= 11, "{t:?}");
        assert!(t.windows(2).all(|w| w[1] > w[0]));
        assert!(t[0] >= 1000.0 && *t.last().unwrap() <= 100_000.0);
        assert_eq!(fmt_tick(20000.0, step), "20000");
        // Budgets past 1e5 keep their digits.
        let (t, step) = ticks(100_000.0, 200_000.0);
        let labels: Vec<String> = t.iter().map(|v| fmt_tick(*v, step)).collect();
        assert_eq!(
            labels,
            ["100000", "120000", "140000", "160000", "180000", "200000"]
        );
        assert_eq!(fmt_tick(0.00125, 0.00025), "0.00125");
        // A spacing of 2.5 keeps its half (12 iterations: 0, 2.5, 5, 7.5, 10).
        let (t, step) = ticks(0.0, 12.0);
        assert_eq!(step, 2.5);
        let labels: Vec<String> = t.iter().map(|v| fmt_tick(*v, step)).collect();
        assert_eq!(labels, ["0.0", "2.5", "5.0", "7.5", "10.0"]);
        assert_eq!(fmt_tick(25.0, 25.0), "25");
        assert_eq!(format_scale(289.0 / 671.0), "0.431");
        assert_eq!(fmt_tick(-0.0, 0.5), "0.0");
        // Degenerate ranges give one tick, never a runaway list.
        assert_eq!(ticks(3.0, 3.0).0, vec![3.0]);
        assert_eq!(ticks(0.0, 1e-310).0.len(), 1);
        assert_eq!(ticks(-f64::MAX, f64::MAX).0.len(), 1);
        assert!(ticks(0.0, 1e300).0.len() <= 21);
    }

    #[test]
    fn viridis_runs_from_purple_to_yellow() {
        assert_eq!(viridis(0.0), "#440154");
        assert_eq!(viridis(1.0), "#fde725");
        assert_eq!(viridis(f64::NAN), "#440154");
        assert_eq!(viridis(7.0), "#fde725");
    }

    /// Points land inside the plot area, at the right place: the largest value at the top
    /// less the 5% headroom, the smallest x at the left edge.
    #[test]
    fn line_chart_places_points() {
        let s = Series {
            label: "a <b>".into(),
            points: vec![(0.0, 0.0), (10.0, 2.0), (f64::NAN, 1.0)],
            color: "red",
            dots: false,
        };
        let svg = line_chart("t & u", "x", "y", &[s]);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("a &lt;b&gt;") && svg.contains("t &amp; u"));
        let line = svg.lines().find(|l| l.contains("<polyline")).unwrap();
        let pts = line.split("points=\"").nth(1).unwrap();
        let pts: Vec<(f64, f64)> = pts
            .trim_end_matches("\"/>")
            .split(' ')
            .map(|p| {
                let (x, y) = p.split_once(',').unwrap();
                (x.parse().unwrap(), y.parse().unwrap())
            })
            .collect();
        assert_eq!(pts.len(), 2, "the NaN point is dropped");
        let ph = H - TOP - BOTTOM;
        assert!((pts[0].0 - LEFT).abs() < 0.1 && (pts[0].1 - (TOP + ph)).abs() < 0.1);
        assert!((pts[1].0 - (W - RIGHT)).abs() < 0.1);
        assert!((pts[1].1 - (TOP + ph - ph / 1.05)).abs() < 0.1, "{pts:?}");
        // The legend stands outside the plot, so it hides no data.
        let key = svg.lines().find(|l| l.contains(r#"width="12""#)).unwrap();
        let x: f64 = key
            .split("x=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert!(x > W - RIGHT && x + 140.0 < W, "legend at x = {x}");
    }

    /// One polygon per triangle, coloured by its coverage.
    #[test]
    fn coverage_map_colours_every_triangle() {
        let cov: Vec<f64> = (0..320).map(|t| f64::from(t) / 319.0).collect();
        let svg = coverage_map("m", "s", &cov);
        let polys: Vec<&str> = svg.lines().filter(|l| l.contains("<polygon")).collect();
        assert_eq!(polys.len(), 320);
        for (t, c) in cov.iter().enumerate() {
            let want = format!("triangle {t}: {c:.3}<");
            let line = polys.iter().find(|l| l.contains(&want)).unwrap();
            assert!(line.contains(&format!("fill=\"{}\"", viridis(*c))));
        }
        // The scale runs to the largest fraction.
        let half: Vec<f64> = cov.iter().map(|c| 0.5 * c).collect();
        let svg = coverage_map("m", "s", &half);
        for (t, c) in half.iter().enumerate() {
            let want = format!("triangle {t}: {c:.3}<");
            let line = svg.lines().find(|l| l.contains(&want)).unwrap();
            assert!(line.contains(&format!("fill=\"{}\"", viridis(2.0 * c))));
        }
        // Every projected point within the map's disc.
        for l in polys {
            let pts = l
                .split("points=\"")
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap();
            for p in pts.split(' ') {
                let (x, y) = p.split_once(',').unwrap();
                let (x, y): (f64, f64) = (x.parse().unwrap(), y.parse().unwrap());
                assert!(((x - 250.0).powi(2) + (y - 270.0).powi(2)).sqrt() <= 210.5);
            }
        }
    }

    /// A straight-ahead direction maps to the centre, a sideways one to the 90-degree ring.
    #[test]
    fn projection_is_azimuthal_equidistant() {
        let (x, y) = project([0.0, 0.0, 1.0], 0.0, 0.0, 180.0);
        assert!(x.abs() < 1e-9 && y.abs() < 1e-9);
        let (x, y) = project([0.0, 2.0, 0.0], 0.0, 0.0, 180.0);
        assert!(x.abs() < 1e-9 && (y + 90.0).abs() < 1e-9, "{x} {y}");
    }

    /// The run report plots every iteration and tabulates it.
    #[test]
    fn run_report_covers_every_iteration() {
        use crate::export::{IterationRow, RunSummary};
        let iterations: Vec<IterationRow> = (0..7u64)
            .map(|i| IterationRow {
                iteration: i,
                design: [i as f64, 10.0, 20.0],
                accepted: i % 2 == 0,
                objective: 0.1 * i as f64,
                best_objective: 0.1 * i as f64,
                best_design: [i as f64, 10.0, 20.0],
                current_design: [i as f64, 10.0, 20.0],
                budget: 1000 + 10 * i,
                temperature: 1.0,
                acceptance_temperature: 1.0,
            })
            .collect();
        let r = RunExport {
            summary: RunSummary {
                run: "r".into(),
                status: "done".into(),
                error: None,
                iterations: 7,
                iterations_done: 7,
                evaluations: 7,
                speculative: 0,
                objective: "voxel".into(),
                best_objective: 0.6,
                best_design: [6.0, 10.0, 20.0],
                best_cone_angle_deg: None,
                settings: serde_json::json!({"objective": "voxel"}),
            },
            iterations,
            evaluations: vec![],
        };
        let files = run_report(&r);
        let get = |n: &str| &files.iter().find(|(f, _)| f == n).unwrap().1;
        let traj = get("trajectory.svg");
        assert!(traj.contains("voxel coverage"));
        // 3 rejected + 4 accepted dots, and the best line through all 7.
        assert_eq!(traj.matches("<circle").count(), 7);
        let best = traj.lines().find(|l| l.contains("<polyline")).unwrap();
        assert_eq!(best.matches(',').count(), 7);
        assert_eq!(get("iterations.csv").lines().count(), 8);
        assert!(get("budget.svg").contains("<polyline"));
        assert_eq!(get("designs.svg").matches("<circle").count(), 21);
    }
}
