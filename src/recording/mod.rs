//! Recorded trajectories in NGSIM formats, converted to the daemon's road frame (metres, seconds).
//!
//! The same conventions as the Python readers (`training/deeptrack_train/ngsim.py`):
//! * raw NGSIM, 18 columns (feet), whitespace or comma separated, optional header (our SUMO scenes
//!   are written in this format);
//! * the per-vehicle metric CSV directory (metres, no Lane_ID: the lane of [`crate::config::ngsim_lane_edges`], 1..=8);
//!   files whose metres were made with 0.3084 m a foot (the shared US-101 files) are found by their
//!   values and rescaled;
//! * time `t = (Global_Time - first Global_Time of the recording) / 1000` seconds;
//! * SUMO floating car data ([`fcd`]), in the site frame of a map drawn from the same network.

pub mod fcd;

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};

pub const M_PER_FT: f64 = 0.3048;

/// One observation of a recording: `x`, `y` in the recording's [`Coords`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Row {
    pub id: i64,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    /// The lane in the road frame (0 in the site frame: the map assigns it).
    pub lane: i32,
    /// Degrees clockwise from north, m/s (where the recording has them).
    pub heading: Option<f64>,
    pub speed: Option<f64>,
    pub length: Option<f64>,
    pub class: Option<&'static str>,
    /// NGSIM's Global_X/Global_Y in metres (state-plane grid): the same position in a site frame;
    /// None where the format has no such columns.
    pub world: Option<(f64, f64)>,
}

/// Which frame a recording's `x`, `y` are in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Coords {
    /// NGSIM's road frame: lateral from the left edge, along the direction of travel.
    Road,
    /// The site's local metric frame (`e`, `n`): the daemon's map matches it.
    Site,
}

impl Row {
    /// The update a client sends for this row, its time shifted by `shift_s` (the one conversion
    /// `deeptrack replay` and the tests use).
    pub fn wire(&self, shift_s: f64, coords: Coords) -> crate::ingest::WireUpdate {
        let u = crate::ingest::WireUpdate {
            id: crate::ingest::WireId::Int(self.id),
            t: self.t + shift_s,
            heading: self.heading,
            speed: self.speed,
            ..Default::default()
        };
        match coords {
            Coords::Road => crate::ingest::WireUpdate {
                x: Some(self.x),
                y: Some(self.y),
                lane: Some(self.lane as i64),
                ..u
            },
            Coords::Site => crate::ingest::WireUpdate {
                e: Some(self.x),
                n: Some(self.y),
                ..u
            },
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Ngsim,
    NgsimMetricDir,
    SumoFcd,
}

impl Format {
    pub fn coords(self) -> Coords {
        match self {
            Format::Ngsim | Format::NgsimMetricDir => Coords::Road,
            Format::SumoFcd => Coords::Site,
        }
    }
}

impl std::str::FromStr for Format {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Format> {
        match s {
            "ngsim" => Ok(Format::Ngsim),
            "ngsim-metric-dir" => Ok(Format::NgsimMetricDir),
            "sumo-fcd" => Ok(Format::SumoFcd),
            _ => bail!("unknown format {s:?} (ngsim, ngsim-metric-dir, sumo-fcd, auto)"),
        }
    }
}

/// A recording: rows sorted by (t, id).
#[derive(Debug, Clone)]
pub struct Recording {
    pub rows: Vec<Row>,
    pub format: Format,
    /// Global_Time (ms) of t = 0.
    pub t0_ms: i64,
}

impl Recording {
    /// The frame of every row's `x`, `y` (its format's).
    pub fn coords(&self) -> Coords {
        self.format.coords()
    }
}

/// Detects the format: a directory is the metric per-vehicle format; SUMO FCD by its start
/// ([`fcd::is_fcd`]); a file with 18 columns raw NGSIM.
pub fn detect(path: &Path) -> Result<Format> {
    if path.is_dir() {
        return Ok(Format::NgsimMetricDir);
    }
    let mut head = Vec::with_capacity(4096);
    let f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    std::io::Read::read_to_end(&mut std::io::Read::take(f, 4096), &mut head)?;
    let head = String::from_utf8_lossy(&head);
    if fcd::is_fcd(&head) {
        return Ok(Format::SumoFcd);
    }
    let first_data = head
        .lines()
        .find(|l| !l.trim().is_empty() && !l.chars().any(|c| c.is_ascii_alphabetic()));
    let Some(line) = first_data else {
        bail!("{}: not a recording (no numeric rows)", path.display())
    };
    let n = split(line).count();
    ensure!(
        n == 18,
        "{}: {n} columns; a raw NGSIM file has 18",
        path.display()
    );
    Ok(Format::Ngsim)
}

fn split(line: &str) -> impl Iterator<Item = &str> {
    let comma = line.contains(',');
    line.split(move |c: char| if comma { c == ',' } else { c.is_whitespace() })
        .filter(move |s| comma || !s.is_empty())
}

fn num(field: Option<&str>, what: &str, line_no: usize) -> Result<f64> {
    let f = field
        .with_context(|| format!("line {line_no}: missing {what}"))?
        .trim();
    f.parse::<f64>()
        .with_context(|| format!("line {line_no}: {what} {f:?} is not a number"))
}

/// Reads a recording in the given (or detected) format.
pub fn read(path: &Path, format: Option<Format>) -> Result<Recording> {
    let format = match format {
        Some(f) => f,
        None => detect(path)?,
    };
    let mut raw = match format {
        Format::Ngsim => read_ngsim_file(path)?,
        Format::NgsimMetricDir => read_metric_dir(path)?,
        Format::SumoFcd => fcd::read(path)?,
    };
    ensure!(!raw.is_empty(), "{}: no rows", path.display());
    let t0_ms = raw.iter().map(|r| r.1).min().unwrap();
    let mut rows: Vec<Row> = raw
        .drain(..)
        .map(|(mut r, gt)| {
            r.t = (gt - t0_ms) as f64 / 1000.0;
            r
        })
        .collect();
    rows.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.id.cmp(&b.id)));
    Ok(Recording {
        rows,
        format,
        t0_ms,
    })
}

fn class_name(c: f64) -> Option<&'static str> {
    match c as i64 {
        1 => Some("motorcycle"),
        2 => Some("car"),
        3 => Some("truck"),
        _ => None,
    }
}

fn read_ngsim_file(path: &Path) -> Result<Vec<(Row, i64)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.chars().any(|c| c.is_ascii_alphabetic()) {
            continue; // header
        }
        let f: Vec<&str> = split(line).collect();
        ensure!(
            f.len() == 18,
            "{} line {}: {} columns, expected 18",
            path.display(),
            i + 1,
            f.len()
        );
        let g = |k: usize, what: &str| num(f.get(k).copied(), what, i + 1);
        out.push((
            Row {
                id: g(0, "Vehicle_ID")? as i64,
                t: 0.0,
                x: g(4, "Local_X")? * M_PER_FT,
                y: g(5, "Local_Y")? * M_PER_FT,
                lane: g(13, "Lane_ID")? as i32,
                length: Some(g(8, "v_Length")? * M_PER_FT),
                class: class_name(g(10, "v_Class")?),
                world: Some((g(6, "Global_X")? * M_PER_FT, g(7, "Global_Y")? * M_PER_FT)),
                ..Row::default()
            },
            g(3, "Global_Time")? as i64,
        ));
    }
    Ok(out)
}

fn read_metric_dir(path: &Path) -> Result<Vec<(Row, i64)>> {
    let mut files: Vec<_> = std::fs::read_dir(path)
        .with_context(|| format!("reading directory {}", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "csv"))
        .collect();
    files.sort();
    ensure!(!files.is_empty(), "{}: no .csv files", path.display());
    let edges = crate::config::ngsim_lane_edges();
    let mut out = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("reading {}", file.display()))?;
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() || line.chars().any(|c| c.is_ascii_alphabetic()) {
                continue;
            }
            let f: Vec<&str> = line.split(',').collect();
            // a raw NGSIM file (18 columns, feet) in a directory would read its feet as metres;
            // the columns after local_y are not read, so a file may stop there
            ensure!(
                (6..=METRIC_COLUMNS).contains(&f.len()),
                "{} line {}: {} columns; the per-vehicle metric format has 6 to {METRIC_COLUMNS}{}",
                file.display(),
                i + 1,
                f.len(),
                if f.len() == 18 {
                    " (this looks like raw NGSIM in feet: pass the file itself)"
                } else {
                    ""
                }
            );
            let g = |k: usize, what: &str| {
                num(f.get(k).copied(), what, i + 1).with_context(|| format!("{}", file.display()))
            };
            out.push((
                Row {
                    id: g(0, "Vehicle_ID")? as i64,
                    t: 0.0,
                    x: g(4, "local_x")?,
                    y: g(5, "local_y")?,
                    ..Row::default()
                },
                g(3, "Global_Time")? as i64,
            ));
        }
    }
    // Vehicle_ID repeats across recording periods: split ids whose rows are > 10 s apart
    out.sort_by_key(|(r, gt)| (r.id, *gt));
    let mut seg = vec![0i64; out.len()];
    let mut n_seg = 0;
    for k in 0..out.len() {
        if k > 0 && (out[k].0.id != out[k - 1].0.id || out[k].1 - out[k - 1].1 > 10_000) {
            n_seg += 1;
        }
        seg[k] = n_seg;
    }
    let mut ids: Vec<i64> = out.iter().map(|r| r.0.id).collect();
    ids.dedup();
    if (n_seg + 1) as usize != ids.len() {
        for (k, r) in out.iter_mut().enumerate() {
            r.0.id = r.0.id * 1000 + seg[k];
        }
    }
    if on_feet_grid(&out, WRONG_M_PER_FT) && !on_feet_grid(&out, M_PER_FT) {
        tracing::warn!(
            dir = %path.display(),
            "lengths are feet x {WRONG_M_PER_FT} (not x {M_PER_FT}): rescaled to metres"
        );
        for (r, _) in out.iter_mut() {
            r.x *= M_PER_FT / WRONG_M_PER_FT;
            r.y *= M_PER_FT / WRONG_M_PER_FT;
        }
    }
    for (r, _) in out.iter_mut() {
        r.lane = crate::ingest::lane_from_x(r.x, &edges);
    }
    Ok(out)
}

/// Columns of the per-vehicle metric format: Vehicle_ID, Frame_ID, Total_Frames, Global_Time,
/// local_x, local_y, v_Vel, v_Acc, H_v_Vel, H_v_Acc, Space_Headway, Time_Headway.
const METRIC_COLUMNS: usize = 12;

/// The factor some published NGSIM metric files used for feet (the shared US-101 files: every
/// length 1.18 % too large; `../shared/data/ngsim-real/README.md`).
pub const WRONG_M_PER_FT: f64 = 0.3084;

/// Every position divided by `m_per_ft` lands on NGSIM's raw 0.001 ft grid: the factor the file's
/// metres were made with.
fn on_feet_grid(rows: &[(Row, i64)], m_per_ft: f64) -> bool {
    let on = |v: f64| {
        let mft = v / m_per_ft * 1000.0;
        (mft - mft.round()).abs() < 1e-3
    };
    !rows.is_empty() && rows.iter().all(|(r, _)| on(r.x) && on(r.y))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metric_files_made_with_0_3084_m_a_foot_are_rescaled() {
        let tmp = tempfile::tempdir().unwrap();
        let write = |name: &str, m_per_ft: f64| {
            let rows: String = (0..3)
                .map(|k| {
                    let (x, y) = (12.345 + k as f64, 100.0 + 14.0 * k as f64);
                    format!(
                        "7,{k},3,{},{},{},0,0,0,0,0,0\n",
                        1000 + 100 * k,
                        x * m_per_ft,
                        y * m_per_ft
                    )
                })
                .collect();
            let dir = tmp.path().join(name);
            std::fs::create_dir(&dir).unwrap();
            std::fs::write(
                dir.join("7.csv"),
                format!("Vehicle_ID,a,b,Global_Time,x,y\n{rows}"),
            )
            .unwrap();
            read_metric_dir(&dir).unwrap()
        };
        for m_per_ft in [WRONG_M_PER_FT, M_PER_FT] {
            let rows = write(&format!("{m_per_ft}"), m_per_ft);
            for (k, (r, _)) in rows.iter().enumerate() {
                let want = (12.345 + k as f64) * M_PER_FT;
                assert!((r.x - want).abs() < 1e-9, "{m_per_ft}: {} vs {want}", r.x);
                assert_eq!(
                    r.lane,
                    crate::ingest::lane_from_x(r.x, &crate::config::ngsim_lane_edges())
                );
            }
        }
    }

    #[test]
    fn a_directory_of_raw_ngsim_files_is_refused_not_read_as_metres() {
        let tmp = tempfile::tempdir().unwrap();
        let raw = "1,17,884,1113433136600,17.22,54.37,6042841.5,2133123.8,14.3,6.4,2,12.5,1.8,2,0,0,0,0\n";
        std::fs::write(tmp.path().join("i80.csv"), raw).unwrap();
        let err = format!("{:#}", read_metric_dir(tmp.path()).unwrap_err());
        assert!(
            err.contains("18 columns") && err.contains("pass the file itself"),
            "{err}"
        );
        // the same row as a file is raw NGSIM, in metres
        let file = tmp.path().join("i80.csv");
        assert_eq!(detect(&file).unwrap(), Format::Ngsim);
        let rows = read_ngsim_file(&file).unwrap();
        assert!((rows[0].0.y - 54.37 * M_PER_FT).abs() < 1e-9);
    }

    #[test]
    fn reads_raw_ngsim_whitespace_and_comma() {
        // removed when dropped, whether the test passes or panics
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let ws = dir.join("a.txt");
        std::fs::write(
            &ws,
            "1 10 2 1000 6.0 100.0 0 0 15 6 2 30 0 1 0 0 0 0\n1 11 2 1100 6.0 103.0 0 0 15 6 2 30 0 1 0 0 0 0\n",
        )
        .unwrap();
        let r = read(&ws, None).unwrap();
        assert_eq!(r.format, Format::Ngsim);
        assert_eq!(r.rows.len(), 2);
        assert!((r.rows[1].t - 0.1).abs() < 1e-12);
        assert!((r.rows[0].x - 6.0 * 0.3048).abs() < 1e-12);
        assert_eq!(r.rows[0].class, Some("car"));
        let bad = dir.join("b.csv");
        std::fs::write(&bad, "1,2,3\n").unwrap();
        assert!(read(&bad, None).unwrap_err().to_string().contains("18"));
        assert!(read(&dir.join("missing.csv"), None).is_err());
    }
}
