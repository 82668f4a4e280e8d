//! Draws a site map and what map matching makes of it, as an SVG (the README's picture): each
//! carriageway's lane edges, and a grid of positions every 3 m coloured by the lane they match
//! (positions off the map are left blank).
//!   cargo run --release --example site_picture -- --config deploy/site/config.toml --out docs/site.svg

use std::fmt::Write;

use deeptrack::config::Config;
use deeptrack::site::Site;

#[path = "common/args.rs"]
mod args;
use args::arg;

const COLOURS: [&str; 6] = [
    "#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02",
];

fn main() -> anyhow::Result<()> {
    let cfg = Config::from_file(arg("--config", "deploy/site/config.toml").as_ref())?;
    let site = Site::load(&cfg.site)?.expect("a site map");
    let (mut lo, mut hi) = (
        (f64::INFINITY, f64::INFINITY),
        (f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for c in &site.carriageways {
        for (e, n) in c.line.points() {
            lo = (lo.0.min(e), lo.1.min(n));
            hi = (hi.0.max(e), hi.1.max(n));
        }
    }
    let pad = 30.0;
    let (w, h) = (hi.0 - lo.0 + 2.0 * pad, hi.1 - lo.1 + 2.0 * pad);
    let scale = 1200.0 / w;
    let px = |e: f64, n: f64| ((e - lo.0 + pad) * scale, (hi.1 + pad - n) * scale);
    let mut svg = String::new();
    writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{:.0}" height="{:.0}" style="background:white">"#,
        w * scale,
        h * scale
    )?;
    let step = 3.0;
    let mut e = lo.0 - pad;
    while e < hi.0 + pad {
        let mut n = lo.1 - pad;
        while n < hi.1 + pad {
            let fill = match site.locate((e, n), None, None) {
                Ok(m) => {
                    COLOURS[(m.lane as usize - 1 + 3 * m.carriageway as usize) % COLOURS.len()]
                }
                Err(_) => "#dddddd",
            };
            let (x, y) = px(e, n);
            writeln!(
                svg,
                r#"<circle cx="{x:.1}" cy="{y:.1}" r="{:.1}" fill="{fill}"/>"#,
                0.35 * step * scale
            )?;
            n += step;
        }
        e += step;
    }
    for c in &site.carriageways {
        for (k, &d) in c.edges.iter().enumerate() {
            let len = c.line.length();
            let pts: Vec<String> = (0..=(len / 5.0) as usize)
                .map(|i| {
                    let ((e, n), _) = c.line.point_at(i as f64 * 5.0, d);
                    let (x, y) = px(e, n);
                    format!("{x:.1},{y:.1}")
                })
                .collect();
            let width = if k == 0 { 2.5 } else { 1.0 };
            writeln!(
                svg,
                r#"<polyline points="{}" fill="none" stroke="black" stroke-width="{width}"/>"#,
                pts.join(" ")
            )?;
        }
        let ((e, n), _) = c.line.point_at(c.line.length() * 0.1, -8.0);
        let (x, y) = px(e, n);
        writeln!(
            svg,
            r#"<text x="{x:.0}" y="{y:.0}" font-family="sans-serif" font-size="16">{} →</text>"#,
            c.name
        )?;
    }
    writeln!(svg, "</svg>")?;
    std::fs::write(arg("--out", "docs/site.svg"), svg)?;
    Ok(())
}
