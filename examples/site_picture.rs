//! Draws a site map and what map matching makes of it, as an SVG (the README's picture): each
//! carriageway's lane edges (the left edge bold), and a grid of positions every metre coloured by
//! the carriageway and lane they match (positions off the map are left blank).
//!   cargo run --release --example site_picture -- --config deploy/site/config.toml --out docs/site.svg

use std::fmt::Write;

use deeptrack::config::Config;
use deeptrack::site::Site;

#[path = "common/args.rs"]
mod args;
use args::arg;

const COLOURS: [&str; 8] = [
    "#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#666666",
];

fn main() -> anyhow::Result<()> {
    let cfg = Config::from_file(arg("--config", "deploy/site/config.toml").as_ref())?;
    let site = Site::load(&cfg.site)?.expect("a site map");
    // the window drawn, in site metres: e0,n0,e1,n1 (default: where the on-ramp lane joins the
    // curve, both carriageways)
    let win: Vec<f64> = arg("--window", "300,-30,640,80")
        .split(',')
        .map(|v| v.parse().expect("--window e0,n0,e1,n1"))
        .collect();
    let (lo, hi) = ((win[0], win[1]), (win[2], win[3]));
    let (w, h) = (hi.0 - lo.0, hi.1 - lo.1);
    let scale = 1200.0 / w;
    let px = |e: f64, n: f64| ((e - lo.0) * scale, (hi.1 - n) * scale);
    let mut svg = String::new();
    writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{:.0}" height="{:.0}" style="background:white">"#,
        w * scale,
        h * scale
    )?;
    let step = 1.0;
    let mut e = lo.0;
    while e < hi.0 {
        let mut n = lo.1;
        while n < hi.1 {
            let Ok(m) = site.locate((e, n), None, None) else {
                n += step;
                continue;
            };
            let fill = COLOURS[(m.lane as usize - 1 + 4 * m.carriageway as usize) % COLOURS.len()];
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
        // the name on the carriageway, where the window shows it
        let len = c.line.length();
        let at = (0..100)
            .map(|k| c.line.point_at(len * k as f64 / 100.0, c.width() * 0.4).0)
            .find(|&(e, n)| {
                e > lo.0 + 20.0 && e < hi.0 - 150.0 && n > lo.1 + 5.0 && n < hi.1 - 5.0
            });
        if let Some((e, n)) = at {
            let (x, y) = px(e, n);
            writeln!(
                svg,
                r#"<text x="{x:.0}" y="{y:.0}" font-family="sans-serif" font-size="18">{}</text>"#,
                c.name
            )?;
        }
    }
    writeln!(svg, "</svg>")?;
    std::fs::write(arg("--out", "docs/site.svg"), svg)?;
    Ok(())
}
