//! Reading data files into tables: CSV (as instruments export it: a header row, comma
//! separated, no quoting needed) and Parquet. Column types are inferred per column:
//! integer, float, else text. Errors name the file and the row.

use std::path::Path;

use polars_core::prelude::*;

#[derive(Debug, thiserror::Error)]
pub enum TabularError {
    #[error("{file}: no such file")]
    Missing { file: String },
    #[error("{file}: {message}")]
    Read { file: String, message: String },
    #[error("{file}: empty file (no header row)")]
    Empty { file: String },
    #[error("{file}: row {row} (line {line}) has {found} fields, the header has {expected}")]
    Ragged {
        file: String,
        row: usize,
        line: usize,
        found: usize,
        expected: usize,
    },
    #[error("{file}: not a readable Parquet file (truncated or corrupt?): {message}")]
    Parquet { file: String, message: String },
    #[error("{file}: unknown format; data files are .csv or .parquet")]
    Format { file: String },
}

pub fn read(path: &Path, label: &str) -> Result<DataFrame, TabularError> {
    let file = label.to_owned();
    let bytes = std::fs::read(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => TabularError::Missing { file: file.clone() },
        _ => TabularError::Read {
            file: file.clone(),
            message: e.to_string(),
        },
    })?;
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => read_csv(&bytes, &file),
        Some("parquet") => {
            if bytes.is_empty() {
                return Err(TabularError::Empty { file });
            }
            stages::table::read_parquet(bytes).map_err(|e| TabularError::Parquet {
                file,
                message: e.to_string(),
            })
        }
        _ => Err(TabularError::Format { file }),
    }
}

fn read_csv(bytes: &[u8], file: &str) -> Result<DataFrame, TabularError> {
    let text = std::str::from_utf8(bytes).map_err(|e| TabularError::Read {
        file: file.into(),
        message: format!("not UTF-8 text: {e}"),
    })?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(TabularError::Empty { file: file.into() });
    };
    let names: Vec<&str> = header.split(',').map(|h| h.trim().trim_matches('"')).collect();
    let mut cells: Vec<Vec<&str>> = vec![Vec::new(); names.len()];
    for (row, (line_index, line)) in lines.enumerate() {
        let fields: Vec<&str> = line.split(',').map(|f| f.trim().trim_matches('"')).collect();
        if fields.len() != names.len() {
            return Err(TabularError::Ragged {
                file: file.into(),
                row,
                line: line_index + 1,
                found: fields.len(),
                expected: names.len(),
            });
        }
        for (c, f) in cells.iter_mut().zip(fields) {
            c.push(f);
        }
    }
    let columns: Vec<Column> = names.iter().zip(cells).map(|(name, values)| infer_column(name, &values)).collect();
    DataFrame::new_infer_height(columns).map_err(|e| TabularError::Read {
        file: file.into(),
        message: e.to_string(),
    })
}

fn infer_column(name: &str, values: &[&str]) -> Column {
    let present = || values.iter().filter(|v| !v.is_empty());
    if present().all(|v| v.parse::<i64>().is_ok()) {
        let v: Vec<Option<i64>> = values.iter().map(|v| v.parse().ok()).collect();
        Column::new(name.into(), v)
    } else if present().all(|v| v.parse::<f64>().is_ok()) {
        let v: Vec<Option<f64>> = values.iter().map(|v| v.parse().ok()).collect();
        Column::new(name.into(), v)
    } else {
        let v: Vec<Option<&str>> = values.iter().map(|v| if v.is_empty() { None } else { Some(*v) }).collect();
        Column::new(name.into(), v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_types_are_inferred_and_ragged_rows_named() {
        let df = read_csv(b"a,b,c\n1,2.5,x\n2,3,y\n", "f.csv").unwrap();
        assert_eq!(df.column("a").unwrap().dtype(), &DataType::Int64);
        assert_eq!(df.column("b").unwrap().dtype(), &DataType::Float64);
        assert_eq!(df.column("c").unwrap().dtype(), &DataType::String);
        let e = read_csv(b"a,b\n1,2\n3\n", "f.csv").unwrap_err().to_string();
        assert!(e.contains("row 1 (line 3)"), "{e}");
        assert!(matches!(read_csv(b"", "f.csv"), Err(TabularError::Empty { .. })));
    }
}
