//! SUMO floating car data (`sumo --fcd-output`): the XML SUMO writes, or the CSV it writes for an
//! output file ending in `.csv` (the same columns as `tools/xml/xml2csv.py`: `timestep_time;
//! vehicle_id;vehicle_x;vehicle_y;vehicle_angle;vehicle_speed;...`).
//!
//! Positions are the network's x/y in metres, which is the site frame of a map drawn from the same
//! network (`net2geojson.py`, `training/deeptrack_train/sumo_site.py`); SUMO's angle is degrees
//! clockwise from north, as an update's heading is. SUMO ids are strings: each gets an integer id
//! in the order it first appears. The XML is read as a stream, so a long simulation costs its rows,
//! not its text.

use std::collections::HashMap;
use std::io::BufRead;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use quick_xml::events::{BytesStart, Event};
use quick_xml::XmlVersion;

use super::Row;

/// Whether the start of a file is SUMO FCD: XML with an `fcd-export` root, or CSV with a
/// `timestep_time` column.
pub fn is_fcd(head: &str) -> bool {
    let first = head.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
    head.contains("<fcd-export") || first.split([';', ',']).any(|c| c == "timestep_time")
}

/// Rows and their times (ms) of an FCD file.
pub fn read(path: &Path) -> Result<Vec<(Row, i64)>> {
    let f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut r = std::io::BufReader::new(f);
    let xml = r.fill_buf()?.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'<');
    let mut ids = Ids::default();
    let rows = if xml {
        read_xml(r, &mut ids)
    } else {
        read_csv(r, &mut ids)
    };
    rows.with_context(|| format!("{}: SUMO FCD", path.display()))
}

/// SUMO's string ids as integers, in the order they appear.
#[derive(Default)]
struct Ids(HashMap<String, i64>);

impl Ids {
    fn of(&mut self, name: &str) -> i64 {
        let n = self.0.len() as i64;
        *self.0.entry(name.to_string()).or_insert(n)
    }
}

/// One vehicle sample: id, time (s), x, y, angle, speed.
fn row(ids: &mut Ids, id: &str, t: f64, xy: (f64, f64), angle: f64, speed: f64) -> (Row, i64) {
    let row = Row {
        id: ids.of(id),
        x: xy.0,
        y: xy.1,
        heading: Some(angle.rem_euclid(360.0)),
        speed: Some(speed.max(0.0)),
        ..Row::default()
    };
    (row, (t * 1000.0).round() as i64)
}

fn read_xml(r: impl BufRead, ids: &mut Ids) -> Result<Vec<(Row, i64)>> {
    let mut reader = quick_xml::Reader::from_reader(r);
    let (mut buf, mut out, mut t) = (Vec::new(), Vec::new(), None);
    loop {
        let ev = reader
            .read_event_into(&mut buf)
            .with_context(|| format!("XML at byte {}", reader.buffer_position()))?;
        match ev {
            Event::Start(e) | Event::Empty(e) if e.name().0 == "timestep" => {
                t = Some(number(&attrs(&e)?, "time")?);
            }
            Event::Start(e) | Event::Empty(e) if e.name().0 == "vehicle" => {
                let a = attrs(&e)?;
                let Some(t) = t else {
                    bail!("a vehicle outside a timestep")
                };
                let id = a.get("id").context("a vehicle without id")?;
                let xy = (number(&a, "x")?, number(&a, "y")?);
                out.push(row(
                    ids,
                    id,
                    t,
                    xy,
                    number(&a, "angle")?,
                    number(&a, "speed")?,
                ));
            }
            Event::Eof => break,
            _ => {}
        }
        buf.clear();
    }
    Ok(out)
}

fn attrs(e: &BytesStart) -> Result<HashMap<String, String>> {
    e.attributes()
        .map(|a| {
            let a = a?;
            let k = a.key.0.to_string();
            Ok((k, a.normalized_value(XmlVersion::Implicit1_0)?.into_owned()))
        })
        .collect()
}

fn number(a: &HashMap<String, String>, k: &str) -> Result<f64> {
    let v = a.get(k).with_context(|| format!("no {k} attribute"))?;
    let x: f64 = v
        .parse()
        .with_context(|| format!("{k}={v:?} is not a number"))?;
    ensure!(x.is_finite(), "{k}={v:?} is not finite");
    Ok(x)
}

const CSV_COLUMNS: [&str; 6] = [
    "timestep_time",
    "vehicle_id",
    "vehicle_x",
    "vehicle_y",
    "vehicle_angle",
    "vehicle_speed",
];

fn read_csv(r: impl BufRead, ids: &mut Ids) -> Result<Vec<(Row, i64)>> {
    let mut lines = r.lines();
    let header = lines.next().context("empty file")??;
    let sep = if header.contains(';') { ';' } else { ',' };
    let names: Vec<&str> = header.split(sep).collect();
    let col = CSV_COLUMNS.map(|c| names.iter().position(|n| *n == c));
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let line = line?;
        let f: Vec<&str> = line.split(sep).collect();
        // timesteps without vehicles (and persons) leave the vehicle columns empty
        let get = |k: usize| col[k].and_then(|c| f.get(c)).copied().unwrap_or("");
        if get(1).is_empty() {
            continue;
        }
        let num = |k: usize| -> Result<f64> {
            let v = get(k);
            let x: f64 = v.parse().with_context(|| {
                format!("line {}: {} {v:?} is not a number", i + 2, CSV_COLUMNS[k])
            })?;
            ensure!(
                x.is_finite(),
                "line {}: {} is not finite",
                i + 2,
                CSV_COLUMNS[k]
            );
            Ok(x)
        };
        out.push(row(
            ids,
            get(1),
            num(0)?,
            (num(2)?, num(3)?),
            num(4)?,
            num(5)?,
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const XML: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<fcd-export xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">
    <timestep time="0.00">
        <vehicle id="f_east.0" x="-295.23" y="-9.00" angle="90.00" type="t8" speed="29.05" pos="4.77" lane="e_up_0"/>
        <vehicle id="f_west.0" x="619.31" y="598.67" angle="210.02" type="t12" speed="33.92" pos="4.91" lane="w_a_0"/>
    </timestep>
    <timestep time="0.10"/>
    <timestep time="0.20">
        <vehicle id="f_east.0" x="-289.42" y="-9.00" angle="90.00" type="t8" speed="29.04" pos="10.58" lane="e_up_0"/>
    </timestep>
</fcd-export>
"#;

    const CSV: &str = "timestep_time;vehicle_id;vehicle_x;vehicle_y;vehicle_angle;vehicle_type;vehicle_speed;vehicle_pos;vehicle_lane\n\
0.00;f_east.0;-295.23;-9.00;90.00;t8;29.05;4.77;e_up_0\n\
0.00;f_west.0;619.31;598.67;210.02;t12;33.92;4.91;w_a_0\n\
0.10;;;;;;;;\n\
0.20;f_east.0;-289.42;-9.00;90.00;t8;29.04;10.58;e_up_0\n";

    #[test]
    fn xml_and_csv_give_the_same_rows() {
        assert!(is_fcd(XML) && is_fcd(CSV) && !is_fcd("1 2 3\n"));
        let a = read_xml(XML.as_bytes(), &mut Ids::default()).unwrap();
        let b = read_csv(CSV.as_bytes(), &mut Ids::default()).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.len(), 3);
        let (r, ms) = &a[2];
        assert_eq!((r.id, *ms), (0, 200));
        assert_eq!(
            (r.x, r.y, r.heading, r.speed),
            (-289.42, -9.0, Some(90.0), Some(29.04))
        );
        assert_eq!(a[1].0.id, 1);
    }

    #[test]
    fn broken_files_say_where() {
        let e = read_xml(
            &b"<fcd-export><vehicle id='a' x='1' y='2' angle='0' speed='1'/>"[..],
            &mut Ids::default(),
        );
        assert!(e.unwrap_err().to_string().contains("outside a timestep"));
        let e = read_xml(XML.replace("29.04", "fast").as_bytes(), &mut Ids::default());
        assert!(format!("{:#}", e.unwrap_err()).contains("speed=\"fast\""));
        let e = read_csv(
            CSV.replace("-289.42", "nan").as_bytes(),
            &mut Ids::default(),
        );
        assert!(format!("{:#}", e.unwrap_err()).contains("line 5"));
    }
}
