//! Splitting a request body into its updates, so that one bad element never costs its neighbours.
//!
//! `serde_json` parses a body as a whole: a single `NaN` or stray byte in element 3 of 5,000 makes
//! the whole array unreadable. This scanner walks the top level of the body once (strings and
//! escapes respected, nesting depth bounded) and hands each element to `serde_json` on its own; an
//! element that does not parse is refused alone, with its reason. Only a body whose *structure* is
//! broken (unbalanced brackets, an unterminated string, not UTF-8, nested deeper than the limit) is
//! refused as a whole. It is hand-written because no crate splits a JSON array tolerantly.

use serde_json::Value;

use super::Reject;

/// Why a whole body was refused; `code` is its stable reason code (and metrics label).
#[derive(Debug, Clone, PartialEq)]
pub enum BodyError {
    NotUtf8,
    Malformed(String),
    TooDeep(usize),
    TooMany(usize),
}

impl BodyError {
    pub fn code(&self) -> &'static str {
        match self {
            BodyError::NotUtf8 | BodyError::Malformed(_) => "malformed",
            BodyError::TooDeep(_) => "too_deep",
            BodyError::TooMany(_) => "batch_too_large",
        }
    }

    pub fn message(&self) -> String {
        match self {
            BodyError::NotUtf8 => "body is not UTF-8".into(),
            BodyError::Malformed(m) => format!("malformed JSON: {m}"),
            BodyError::TooDeep(d) => format!("JSON nested deeper than {d} levels"),
            BodyError::TooMany(n) => {
                format!("more than {n} updates in one batch (limits.max_batch)")
            }
        }
    }
}

/// One element of a body: its JSON, or why it could not be read.
pub type Item = Result<Value, Reject>;

/// The updates a body's elements hold (an SDSM one per object), refused as a whole over
/// `max_batch`: what the rate budget charges, so that a message of many objects costs them all.
pub fn updates(items: &[Item], max_batch: usize) -> Result<usize, BodyError> {
    let n: usize = items
        .iter()
        .map(|i| match i {
            Ok(v) if super::sdsm::is_sdsm(v) => {
                v["objects"].as_array().map_or(1, |a| a.len().max(1))
            }
            _ => 1,
        })
        .sum();
    if n > max_batch {
        return Err(BodyError::TooMany(max_batch));
    }
    Ok(n)
}

fn parse_element(text: &str, where_: impl Fn() -> String) -> Item {
    serde_json::from_str::<Value>(text)
        .map_err(|e| Reject::new("malformed", format!("malformed JSON {}: {e}", where_())))
}

/// Walks JSON text outside strings (escapes respected) and tracks the bracket depth.
#[derive(Default)]
struct Scanner {
    depth: usize,
    in_str: bool,
    esc: bool,
}

impl Scanner {
    /// Feeds one byte; returns it when it is structural (outside a string), with the depth before it.
    fn step(&mut self, b: u8) -> Result<Option<(u8, usize)>, BodyError> {
        if self.in_str {
            match (self.esc, b) {
                (true, _) => self.esc = false,
                (false, b'\\') => self.esc = true,
                (false, b'"') => self.in_str = false,
                _ => {}
            }
            return Ok(None);
        }
        let before = self.depth;
        match b {
            b'"' => self.in_str = true,
            b'[' | b'{' => self.depth += 1,
            b']' | b'}' => {
                self.depth = self
                    .depth
                    .checked_sub(1)
                    .ok_or_else(|| BodyError::Malformed("unbalanced brackets".into()))?
            }
            _ => {}
        }
        Ok(Some((b, before)))
    }

    fn balanced(&self) -> bool {
        !self.in_str && self.depth == 0
    }
}

/// Deepest nesting of `text` (0 for a scalar), or an error for an unterminated string or
/// unbalanced brackets. Stops counting past `limit`.
fn depth(text: &[u8], limit: usize) -> Result<usize, BodyError> {
    let (mut sc, mut max) = (Scanner::default(), 0usize);
    for &b in text {
        sc.step(b)?;
        max = max.max(sc.depth);
        if max > limit {
            return Err(BodyError::TooDeep(limit));
        }
    }
    if !sc.balanced() {
        return Err(BodyError::Malformed(
            "unterminated string or unbalanced brackets".into(),
        ));
    }
    Ok(max)
}

/// The elements of a JSON body: an array of updates, or one update object.
pub fn split_json(body: &[u8], max_batch: usize, max_depth: usize) -> Result<Vec<Item>, BodyError> {
    let text = std::str::from_utf8(body).map_err(|_| BodyError::NotUtf8)?;
    depth(text.as_bytes(), max_depth)?;
    let trimmed = text.trim_matches(|c: char| c.is_ascii_whitespace());
    if trimmed.starts_with('{') {
        return Ok(vec![parse_element(trimmed, || "in the update".into())]);
    }
    let Some(inner) = trimmed.strip_prefix('[').and_then(|r| r.strip_suffix(']')) else {
        return Err(BodyError::Malformed(
            "expected a JSON array of updates or one update object".into(),
        ));
    };
    // split the array's inside at commas on its top level
    let (mut sc, mut start) = (Scanner::default(), 0usize);
    let mut parts: Vec<&str> = Vec::new();
    for (i, &b) in inner.as_bytes().iter().enumerate() {
        if let Some((b',', 0)) = sc.step(b)? {
            parts.push(&inner[start..i]);
            start = i + 1;
            if parts.len() > max_batch {
                return Err(BodyError::TooMany(max_batch));
            }
        }
    }
    let last = &inner[start..];
    if !(parts.is_empty() && last.trim().is_empty()) {
        parts.push(last);
    }
    if parts.len() > max_batch {
        return Err(BodyError::TooMany(max_batch));
    }
    Ok(parts
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if p.trim().is_empty() {
                Err(Reject::new("malformed", format!("element {i} is empty")))
            } else {
                parse_element(p, || format!("in element {i}"))
            }
        })
        .collect())
}

/// The lines of an NDJSON body, each an update (blank lines skipped).
pub fn split_ndjson(
    body: &[u8],
    max_batch: usize,
    max_depth: usize,
) -> Result<Vec<Item>, BodyError> {
    let text = std::str::from_utf8(body).map_err(|_| BodyError::NotUtf8)?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        if out.len() >= max_batch {
            return Err(BodyError::TooMany(max_batch));
        }
        out.push(match depth(line.as_bytes(), max_depth) {
            Err(BodyError::TooDeep(d)) => Err(Reject::new(
                "too_deep",
                format!("line {} is nested deeper than {d} levels", n + 1),
            )),
            _ => parse_element(line, || format!("on line {}", n + 1)),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_sdsm_costs_its_objects_and_a_body_of_them_is_bounded() {
        let sdsm = |n: usize| serde_json::json!({"sdsm_time_stamp": {}, "objects": vec![serde_json::json!({}); n]});
        let items: Vec<Item> = vec![
            Ok(sdsm(200)),
            Ok(serde_json::json!({"id": 1})),
            Err(Reject::new("malformed", "x")),
        ];
        assert_eq!(updates(&items, 5000), Ok(202));
        assert_eq!(
            updates(&[Ok(sdsm(0))], 5000),
            Ok(1),
            "an empty message still costs one"
        );
        let many: Vec<Item> = (0..30).map(|_| Ok(sdsm(255))).collect();
        assert_eq!(
            updates(&many, 5000),
            Err(BodyError::TooMany(5000)),
            "30 x 255 objects"
        );
    }

    fn labels(items: &[Item]) -> Vec<&'static str> {
        items
            .iter()
            .map(|i| match i {
                Ok(_) => "ok",
                Err(r) => r.label,
            })
            .collect()
    }

    #[test]
    fn a_bad_element_is_refused_alone() {
        let b = br#"[{"a": 1}, {"t": NaN}, {"s": "x,]}\"y"}, 7 , {oops}]"#;
        let items = split_json(b, 100, 8).unwrap();
        assert_eq!(labels(&items), ["ok", "malformed", "ok", "ok", "malformed"]);
        assert_eq!(items[2].as_ref().unwrap()["s"], "x,]}\"y");
        let r = items[1].as_ref().unwrap_err();
        assert!(r.reason.contains("element 1"), "{}", r.reason);
    }

    #[test]
    fn bodies_and_their_errors() {
        assert_eq!(split_json(b" {\"a\":1} ", 10, 8).unwrap().len(), 1);
        assert_eq!(split_json(b"[]", 10, 8).unwrap().len(), 0);
        assert_eq!(split_json(b"[1,,2]", 10, 8).unwrap().len(), 3);
        for bad in [&b"[1,"[..], b"[\"abc", b"]", b"5", b"[1]]"] {
            assert!(
                split_json(bad, 10, 8).is_err(),
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
        assert_eq!(
            split_json(b"[1,2,3]", 2, 8).unwrap_err().code(),
            "batch_too_large"
        );
        assert_eq!(
            split_json(&[b'[', 0xff, b']'], 2, 8).unwrap_err().code(),
            "malformed"
        );
        let deep = "[".repeat(100_000) + &"]".repeat(100_000);
        assert_eq!(
            split_json(deep.as_bytes(), 10, 8).unwrap_err().code(),
            "too_deep"
        );
    }

    #[test]
    fn ndjson_lines() {
        let nd = split_ndjson(
            b"{\"a\":1}\n\n{oops\n{\"b\":2}\n[[[[[[[[[1]]]]]]]]]\n",
            10,
            8,
        )
        .unwrap();
        assert_eq!(labels(&nd), ["ok", "malformed", "ok", "too_deep"]);
        assert!(nd[1].as_ref().unwrap_err().reason.contains("line 3"));
        assert!(split_ndjson(b"1\n2\n3\n", 2, 8).is_err());
    }
}
