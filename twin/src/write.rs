//! Writing the campaign: CSV as the instruments export it (fixed decimals, so the
//! bytes depend only on the values), Parquet for truth tables, atomically.

use std::fmt::Write as _;
use std::path::Path;

use polars_core::prelude::DataFrame;

use crate::TwinError;

/// A CSV column: header and its values formatted with a fixed number of decimals
/// (0 for integers), or text.
pub enum CsvColumn<'a> {
    Float(&'a str, &'a [f64], usize),
    /// Scientific notation with this many digits after the point, as FEM exports write.
    Sci(&'a str, &'a [f64], usize),
    Int(&'a str, &'a [i64]),
    Text(&'a str, &'a [String]),
}

pub fn csv(columns: &[CsvColumn]) -> String {
    let rows = columns
        .iter()
        .map(|c| match c {
            CsvColumn::Float(_, v, _) | CsvColumn::Sci(_, v, _) => v.len(),
            CsvColumn::Int(_, v) => v.len(),
            CsvColumn::Text(_, v) => v.len(),
        })
        .min()
        .unwrap_or(0);
    let mut out = String::new();
    let header: Vec<&str> = columns
        .iter()
        .map(|c| match c {
            CsvColumn::Float(h, ..) | CsvColumn::Sci(h, ..) | CsvColumn::Int(h, _) | CsvColumn::Text(h, _) => *h,
        })
        .collect();
    out.push_str(&header.join(","));
    out.push('\n');
    for r in 0..rows {
        for (k, c) in columns.iter().enumerate() {
            if k > 0 {
                out.push(',');
            }
            let _ = match c {
                CsvColumn::Float(_, v, d) => {
                    // -0.000 and 0.000 must print alike
                    let x = if v[r] == 0.0 { 0.0 } else { v[r] };
                    write!(out, "{:.*}", *d, x)
                }
                CsvColumn::Sci(_, v, d) => {
                    let x = if v[r] == 0.0 { 0.0 } else { v[r] };
                    write!(out, "{:.*e}", *d, x)
                }
                CsvColumn::Int(_, v) => write!(out, "{}", v[r]),
                CsvColumn::Text(_, v) => write!(out, "{}", v[r]),
            };
        }
        out.push('\n');
    }
    out
}

/// Writes bytes to `path` through a temp file and a rename.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), TwinError> {
    let io = |e: std::io::Error| TwinError::Io(path.display().to_string(), e);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

pub fn parquet(path: &Path, frame: &DataFrame) -> Result<(), TwinError> {
    let bytes = stages::table::parquet_bytes(frame).map_err(|e| TwinError::Table(path.display().to_string(), e.to_string()))?;
    atomic_write(path, &bytes)
}
