//! The authors' match-file format (zlthinker/RMBP), parsed and written here so that `rmbp filter`
//! costs little more than the filter itself: no NumPy import, no Python-level parse (on a
//! 38,550-row file the Python reader took about 0.15 s, this one about 0.01 s).
//!
//! A match file holds a first line N, then N lines `x1 y1 z1 x2 y2 z2 value`: a source point, its
//! matched target point and a per-match value (the prior on input, the belief on output). A file
//! whose lines all hold an 8th field, `x1 y1 z1 x2 y2 z2 prior belief` as `rmbp register --matches`
//! writes it, is read too: the 7th field is the value and the 8th is kept apart. ASCII
//! whitespace separates fields, as in the authors' C++ reader (`>>` in the C locale); blank lines
//! are ignored. (Splitting on Unicode whitespace instead took half of the parse's time.)

use rayon::prelude::*;

use crate::Point3;

/// The rows of a match file.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchRows {
    /// The source point of each match.
    pub points_source: Vec<Point3>,
    /// The target point of each match.
    pub points_target: Vec<Point3>,
    /// The 7th column of each match (the prior, or the belief of a filter's output).
    pub values: Vec<f64>,
    /// The 8th column, in a file that has one on every line (a belief beside the prior).
    pub beliefs: Option<Vec<f64>>,
}

/// Why a text is not a match file. `line` is the 1-based line number in the file (blank lines
/// counted) and `text` that line as written.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchFileError {
    /// No non-blank line at all.
    #[error("empty file, expected a first line N")]
    Empty,
    /// The first non-blank line is not a single non-negative integer.
    #[error("first line must be the match count N, got {text:?}")]
    Header {
        /// The first non-blank line.
        text: String,
    },
    /// The header's N differs from the number of match lines.
    #[error("header says N = {count} but {lines} match lines follow")]
    Count {
        /// The header's N.
        count: usize,
        /// The number of non-blank lines after it.
        lines: usize,
    },
    /// A first match line without 7 or 8 fields.
    #[error("line {line} has {fields} fields, expected 7 (x1 y1 z1 x2 y2 z2 prior) or 8 (x1 y1 z1 x2 y2 z2 prior belief): {text:?}")]
    Fields {
        /// 1-based line number.
        line: usize,
        /// Its number of fields.
        fields: usize,
        /// The line.
        text: String,
    },
    /// A later match line whose field count differs from the first match line's.
    #[error("line {line} has {fields} fields, expected {expected} as the first match line (line {first}) has: {text:?}")]
    Mixed {
        /// 1-based line number.
        line: usize,
        /// Its number of fields.
        fields: usize,
        /// The first match line's number of fields (7 or 8).
        expected: usize,
        /// 1-based line number of the first match line.
        first: usize,
        /// The line.
        text: String,
    },
    /// A field that is not a number.
    #[error("line {line} is not numeric: {text:?}")]
    NotNumeric {
        /// 1-based line number.
        line: usize,
        /// The line.
        text: String,
    },
    /// A NaN or infinite field.
    #[error("line {line} holds a non-finite value: {text:?}")]
    NonFinite {
        /// 1-based line number.
        line: usize,
        /// The line.
        text: String,
    },
}

/// Parses a match file's text.
pub fn parse_match_text(text: &str) -> Result<MatchRows, MatchFileError> {
    let mut lines = text.lines().enumerate().filter(|(_, line)| !line.trim_ascii().is_empty());
    let (_, header) = lines.next().ok_or(MatchFileError::Empty)?;
    let mut header_fields = header.split_ascii_whitespace();
    let count = match (header_fields.next(), header_fields.next()) {
        (Some(field), None) if field.bytes().all(|b| b.is_ascii_digit()) => field.parse::<usize>().ok(),
        _ => None,
    }
    .ok_or_else(|| MatchFileError::Header { text: header.to_string() })?;
    let body: Vec<(usize, &str)> = lines.collect();
    if body.len() != count {
        return Err(MatchFileError::Count { count, lines: body.len() });
    }
    // The first match line sets the layout, 7 or 8 fields; every other line must follow it (a
    // file that mixes them is damaged, and guessing which column is the prior would be wrong).
    let layout = match body.first() {
        None => Layout { fields: 7, first: 0 },
        Some(&(index, line)) => match line.split_ascii_whitespace().count() {
            fields @ (7 | 8) => Layout { fields, first: index + 1 },
            // Read as a 7-field line: a non-numeric field is the error to report, if there is one.
            _ => return Err(parse_line(index + 1, line, Layout { fields: 7, first: index + 1 }).unwrap_err()),
        },
    };
    // Lines are parsed in parallel (number parsing is nearly all of the time); the first bad line
    // in file order is the one reported, whatever the thread timing.
    let parsed: Vec<Result<[f64; 8], MatchFileError>> =
        body.par_iter().with_min_len(1024).map(|&(index, line)| parse_line(index + 1, line, layout)).collect();
    let mut rows = MatchRows {
        points_source: Vec::with_capacity(count),
        points_target: Vec::with_capacity(count),
        values: Vec::with_capacity(count),
        beliefs: (layout.fields == 8).then(|| Vec::with_capacity(count)),
    };
    for row in parsed {
        let fields = row?;
        rows.points_source.push([fields[0], fields[1], fields[2]]);
        rows.points_target.push([fields[3], fields[4], fields[5]]);
        rows.values.push(fields[6]);
        if let Some(beliefs) = rows.beliefs.as_mut() {
            beliefs.push(fields[7]);
        }
    }
    Ok(rows)
}

/// A file's match-line layout: its field count (7 or 8) and the line that set it.
#[derive(Debug, Clone, Copy)]
struct Layout {
    fields: usize,
    first: usize,
}

/// One match line (`number`: its 1-based line number in the file); an 8th field is 0 in a
/// 7-field layout.
fn parse_line(number: usize, line: &str, layout: Layout) -> Result<[f64; 8], MatchFileError> {
    let mut fields = [0.0f64; 8];
    let mut filled = 0;
    for field in line.split_ascii_whitespace() {
        if filled < layout.fields {
            fields[filled] = field.parse::<f64>().map_err(|_| MatchFileError::NotNumeric { line: number, text: line.to_string() })?;
        }
        filled += 1;
    }
    if filled != layout.fields {
        let text = line.to_string();
        return Err(if number == layout.first {
            MatchFileError::Fields { line: number, fields: filled, text }
        } else {
            MatchFileError::Mixed { line: number, fields: filled, expected: layout.fields, first: layout.first, text }
        });
    }
    if fields.iter().any(|v| !v.is_finite()) {
        return Err(MatchFileError::NonFinite { line: number, text: line.to_string() });
    }
    Ok(fields)
}

/// The match-file text of `values.len()` matches: the first line N, then
/// `x1 y1 z1<TAB>x2 y2 z2<TAB>value` per match, every float as Python's `repr` writes it (the
/// shortest text that reads back to the same double), so a round trip loses nothing.
///
/// Panics when the three slices differ in length (a caller's bug; the binding checks first).
pub fn format_match_text(points_source: &[Point3], points_target: &[Point3], values: &[f64]) -> String {
    assert!(points_source.len() == values.len() && points_target.len() == values.len(), "match rows differ in length");
    let mut out = String::with_capacity(24 + values.len() * 140);
    out.push_str(&values.len().to_string());
    out.push('\n');
    for ((p, q), value) in points_source.iter().zip(points_target).zip(values) {
        for (i, coordinate) in p.iter().chain(q).enumerate() {
            if i > 0 {
                out.push(if i == 3 { '\t' } else { ' ' });
            }
            push_python_repr(&mut out, *coordinate);
        }
        out.push('\t');
        push_python_repr(&mut out, *value);
        out.push('\n');
    }
    out
}

/// Appends `value` as Python's `repr(float)`: the shortest round-trip digits, positional from
/// 1e-4 up to 1e16 with a `.0` on whole numbers, otherwise `d.ddde-XX` / `d.ddde+XX`. Where two
/// equally short spellings lie equally near the double (562949953421312.25: `.2` or `.3`),
/// Python rounds the tie to an even last digit and Rust's formatter may not; both read back to
/// the same double, so only the spelling differs.
fn push_python_repr(out: &mut String, value: f64) {
    if !value.is_finite() {
        out.push_str(if value.is_nan() { "nan" } else if value > 0.0 { "inf" } else { "-inf" });
        return;
    }
    let magnitude = value.abs();
    if magnitude != 0.0 && !(1e-4..1e16).contains(&magnitude) {
        // Rust's `{:e}` gives the same shortest digits as `{}`; only the exponent's spelling
        // differs (`1.5e-7` against Python's `1.5e-07`).
        let text = format!("{value:e}");
        let (mantissa, exponent) = text.split_once('e').unwrap_or((&text, "0"));
        let (sign, digits) = match exponent.strip_prefix('-') {
            Some(rest) => ('-', rest),
            None => ('+', exponent),
        };
        out.push_str(mantissa);
        out.push('e');
        out.push(sign);
        if digits.len() < 2 {
            out.push('0');
        }
        out.push_str(digits);
    } else {
        // `{:?}` is the shortest round-trip text and keeps the `.0` of whole numbers, positional
        // in this range like Python's.
        out.push_str(&format!("{value:?}"));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_is_exact() {
        let ps = vec![[0.1, -2.5e-7, 3.0], [1e20, 0.0, -0.0]];
        let qs = vec![[1.0 / 3.0, 123456.789, 1e-4], [9_999_999_999_999_998.0, 1e16, 5e-324]];
        let values = vec![0.5, 1.0];
        let text = format_match_text(&ps, &qs, &values);
        let rows = parse_match_text(&text).unwrap();
        assert_eq!(rows.points_source, ps);
        assert_eq!(rows.points_target, qs);
        assert_eq!(rows.values, values);
    }

    #[test]
    fn an_eighth_column_is_read_as_the_belief() {
        // `rmbp register --matches` writes the prior and the belief: the prior stays the value.
        let rows = parse_match_text("2\n0 0 0\t1 1 1\t0.5\t0.25\n1 2 3\t4 5 6\t0.75\t1.0\n").unwrap();
        assert_eq!(rows.values, vec![0.5, 0.75]);
        assert_eq!(rows.beliefs, Some(vec![0.25, 1.0]));
        assert_eq!(rows.points_target[1], [4.0, 5.0, 6.0]);
        assert_eq!(parse_match_text("1\n0 0 0 1 1 1 0.5\n").unwrap().beliefs, None);
        assert!(matches!(parse_match_text("1\n0 0 0 1 1 1 0.5 nan\n"), Err(MatchFileError::NonFinite { line: 2, .. })));
    }

    #[test]
    fn floats_are_spelled_as_python_repr() {
        let cases = [
            (0.1, "0.1"),
            (1.0, "1.0"),
            (-0.0, "-0.0"),
            (1e-4, "0.0001"),
            (1e-5, "1e-05"),
            (-2.5e-7, "-2.5e-07"),
            (1e16, "1e+16"),
            (9_999_999_999_999_998.0, "9999999999999998.0"),
            (1.5e300, "1.5e+300"),
            (5e-324, "5e-324"),
            (123456.789, "123456.789"),
        ];
        for (value, expected) in cases {
            let mut out = String::new();
            push_python_repr(&mut out, value);
            assert_eq!(out, expected, "{value}");
        }
    }

    #[test]
    fn errors_name_the_line() {
        assert_eq!(parse_match_text(""), Err(MatchFileError::Empty));
        assert!(matches!(parse_match_text("abc\n"), Err(MatchFileError::Header { .. })));
        assert!(matches!(parse_match_text("3\n0 0 0 1 1 1 0.5\n"), Err(MatchFileError::Count { count: 3, lines: 1 })));
        let blank_then_short = "2\n0 0 0 1 1 1 0.5\n\n0 0 0 1 1 1\n";
        assert!(matches!(
            parse_match_text(blank_then_short),
            Err(MatchFileError::Mixed { line: 4, fields: 6, expected: 7, first: 2, .. })
        ));
        assert!(matches!(parse_match_text("1\n\n0 0 0 1 1 1\n"), Err(MatchFileError::Fields { line: 3, fields: 6, .. })));
        assert!(matches!(parse_match_text("1\n0 0 0 1 1 1 0.5 0.9 2\n"), Err(MatchFileError::Fields { line: 2, fields: 9, .. })));
        assert!(matches!(
            parse_match_text("2\n0 0 0 1 1 1 0.5 0.9\n0 0 0 1 1 1 0.5\n"),
            Err(MatchFileError::Mixed { line: 3, fields: 7, expected: 8, first: 2, .. })
        ));
        assert!(matches!(parse_match_text("1\n0 0 0 1 1 x 0.5\n"), Err(MatchFileError::NotNumeric { line: 2, .. })));
        assert!(matches!(parse_match_text("1\r\n0 0 nan 1 1 1 0.5\r\n"), Err(MatchFileError::NonFinite { line: 2, .. })));
        let rows = parse_match_text("  1 \r\n\t0 0 0   1 1 1 0.5 \r\n\r\n").unwrap();
        assert_eq!(rows.values, vec![0.5]);
        // Only ASCII whitespace separates fields (the authors' reader): a no-break space does not.
        assert!(matches!(parse_match_text("1\n0 0 0\u{a0}1 1 1 0.5\n"), Err(MatchFileError::NotNumeric { line: 2, .. })));
    }
}
