//! Reading and checking input columns at the stage boundary, building output frames,
//! and the one Parquet encoding every artifact and truth file uses.
//!
//! Every check names the artifact, the column and the row (0-based data row), so a
//! bad input file reads as a user's mistake, not as a crash.

use polars_core::prelude::*;
use polars_io::prelude::*;

use crate::api::{StageError, Table};

/// Column values as f64. Integer columns are widened; text columns are rejected with
/// the first row that does not read as a number.
pub fn f64_column(table: &Table, name: &str) -> Result<Vec<f64>, StageError> {
    optional_f64_column(table, name)?
        .into_iter()
        .enumerate()
        .map(|(row, v)| v.ok_or_else(|| bad(table, name, row, "missing value (null)")))
        .collect()
}

/// Column values as f64 where a null means "no value" (a thesis value an experiment
/// has none of, say); a present value must still be finite.
pub fn optional_f64_column(table: &Table, name: &str) -> Result<Vec<Option<f64>>, StageError> {
    let column = get(table, name)?;
    let values: Vec<Option<f64>> = match column.dtype() {
        DataType::Float64 => column.f64()?.iter().collect(),
        DataType::Float32 => column.f32()?.iter().map(|v| v.map(f64::from)).collect(),
        DataType::Int64 => column.i64()?.iter().map(|v| v.map(|v| v as f64)).collect(),
        DataType::Int32 => column.i32()?.iter().map(|v| v.map(f64::from)).collect(),
        DataType::UInt32 => column.u32()?.iter().map(|v| v.map(f64::from)).collect(),
        DataType::String => {
            let at = column
                .str()?
                .iter()
                .position(|v| v.is_some_and(|s| s.trim().parse::<f64>().is_err()))
                .map(|row| {
                    let text = column.str().ok().and_then(|c| c.get(row)).unwrap_or("");
                    format!(" (row {row} holds {text:?})")
                })
                .unwrap_or_default();
            return Err(wrong_type(table, name, "a number", column.dtype(), at));
        }
        other => return Err(wrong_type(table, name, "a number", other, String::new())),
    };
    values
        .into_iter()
        .enumerate()
        .map(|(row, v)| match v {
            Some(v) if !v.is_finite() => Err(bad(table, name, row, &format!("value {v} is not finite"))),
            v => Ok(v),
        })
        .collect()
}

/// Column values as i64 (integer columns only; floats holding integers are accepted).
pub fn i64_column(table: &Table, name: &str) -> Result<Vec<i64>, StageError> {
    optional_i64_column(table, name)?
        .into_iter()
        .enumerate()
        .map(|(row, v)| v.ok_or_else(|| bad(table, name, row, "missing value (null)")))
        .collect()
}

/// Column values as i64 where a null means "no value".
pub fn optional_i64_column(table: &Table, name: &str) -> Result<Vec<Option<i64>>, StageError> {
    let column = get(table, name)?;
    match column.dtype() {
        DataType::Int64 | DataType::Int32 | DataType::UInt32 | DataType::UInt64 => {
            let cast = column.cast(&DataType::Int64)?;
            Ok(cast.i64()?.iter().collect())
        }
        DataType::Float64 => optional_f64_column(table, name)?
            .into_iter()
            .enumerate()
            .map(|(row, v)| match v {
                Some(v) if v.fract() != 0.0 || v.abs() >= 9.0e15 => Err(bad(table, name, row, &format!("{v} is not an integer"))),
                v => Ok(v.map(|v| v as i64)),
            })
            .collect(),
        other => Err(wrong_type(table, name, "an integer", other, String::new())),
    }
}

/// Column values as text; numbers are accepted and printed (ids like `12`).
pub fn str_column(table: &Table, name: &str) -> Result<Vec<String>, StageError> {
    let column = get(table, name)?;
    let cast = column.cast(&DataType::String)?;
    cast.str()?
        .iter()
        .enumerate()
        .map(|(row, v)| v.map(str::to_owned).ok_or_else(|| bad(table, name, row, "missing value (null)")))
        .collect()
}

pub fn bool_column(table: &Table, name: &str) -> Result<Vec<bool>, StageError> {
    let column = get(table, name)?;
    match column.dtype() {
        DataType::Boolean => column
            .bool()?
            .iter()
            .enumerate()
            .map(|(row, v)| v.ok_or_else(|| bad(table, name, row, "missing value (null)")))
            .collect(),
        other => Err(wrong_type(table, name, "a boolean", other, String::new())),
    }
}

/// Rejects an input with no rows.
pub fn require_rows(table: &Table, min_rows: usize) -> Result<(), StageError> {
    let rows = table.frame.height();
    if rows == 0 {
        return Err(StageError::Empty {
            artifact: table.source.clone(),
        });
    }
    if rows < min_rows {
        return Err(StageError::Invalid {
            artifact: table.source.clone(),
            message: format!("{rows} rows, at least {min_rows} needed"),
        });
    }
    Ok(())
}

/// Checks that a time or position column strictly increases, naming the first row
/// that does not.
pub fn require_increasing(table: &Table, name: &str, values: &[f64]) -> Result<(), StageError> {
    match values.windows(2).position(|w| w[1] <= w[0]) {
        None => Ok(()),
        Some(i) => Err(bad(
            table,
            name,
            i + 1,
            &format!(
                "not increasing ({} follows {}); the stream must be in time order",
                values[i + 1],
                values[i]
            ),
        )),
    }
}

/// Checks |value| <= limit; a violation by about a factor 1000 is reported as a likely
/// unit mistake (millimetres where metres are expected).
pub fn require_magnitude(table: &Table, name: &str, values: &[f64], limit: f64, unit: &str) -> Result<(), StageError> {
    match values.iter().position(|v| v.abs() > limit) {
        None => Ok(()),
        Some(row) => {
            let v = values[row];
            let hint = if v.abs() / 1000.0 <= limit {
                format!("; this looks like a value in milli{unit}, the column must be in {unit}")
            } else {
                String::new()
            };
            Err(bad(
                table,
                name,
                row,
                &format!("{v} exceeds the plausible magnitude {limit} {unit}{hint}"),
            ))
        }
    }
}

fn get<'a>(table: &'a Table, name: &str) -> Result<&'a Column, StageError> {
    table.frame.column(name).map_err(|_| StageError::MissingColumn {
        artifact: table.source.clone(),
        column: name.to_owned(),
    })
}

fn wrong_type(table: &Table, name: &str, expected: &'static str, found: &DataType, at: String) -> StageError {
    StageError::WrongType {
        artifact: table.source.clone(),
        column: name.to_owned(),
        expected,
        found: found.to_string(),
        at,
    }
}

pub fn bad(table: &Table, column: &str, row: usize, message: &str) -> StageError {
    StageError::BadValue {
        artifact: table.source.clone(),
        column: column.to_owned(),
        row,
        message: message.to_owned(),
    }
}

/// Builds a frame from named columns of equal length.
pub fn frame(columns: Vec<Column>) -> Result<DataFrame, StageError> {
    Ok(DataFrame::new_infer_height(columns)?)
}

pub fn f64s(name: &str, values: Vec<f64>) -> Column {
    Column::new(name.into(), values)
}

/// An integer column with nulls where there is no value.
pub fn optional_i64s(name: &str, values: Vec<Option<i64>>) -> Column {
    Column::new(name.into(), values)
}

/// A float column with nulls where there is no value.
pub fn optional_f64s(name: &str, values: Vec<Option<f64>>) -> Column {
    Column::new(name.into(), values)
}

/// Single precision, for bulky truth signals where 7 digits are plenty.
pub fn f32s(name: &str, values: Vec<f64>) -> Column {
    Column::new(name.into(), values.into_iter().map(|v| v as f32).collect::<Vec<f32>>())
}

/// Raw instrument counts: 32-bit integers, as a logger stores them.
pub fn i32s(name: &str, values: Vec<i32>) -> Column {
    Column::new(name.into(), values)
}

pub fn i64s(name: &str, values: Vec<i64>) -> Column {
    Column::new(name.into(), values)
}

/// A string column with nulls where there is no value.
pub fn optional_strs(name: &str, values: Vec<Option<String>>) -> Column {
    Column::new(name.into(), values)
}

pub fn strs(name: &str, values: Vec<String>) -> Column {
    Column::new(name.into(), values)
}

pub fn bools(name: &str, values: Vec<bool>) -> Column {
    Column::new(name.into(), values)
}

/// The project's one Parquet encoding: zstd, statistics on, one row group. Polars
/// writes no version string and no timestamp, so equal frames give equal bytes.
pub fn parquet_bytes(frame: &DataFrame) -> Result<Vec<u8>, PolarsError> {
    parquet_bytes_with_metadata(frame, &[])
}

/// The same encoding with key-value metadata, written twice so that every reader finds
/// it: as the file's own key-value pairs (DuckDB's `parquet_kv_metadata`, in the order
/// given), and as the schema metadata inside `ARROW:schema`, which is where pyarrow's
/// `schema.metadata` looks when that key exists.
pub fn parquet_bytes_with_metadata(frame: &DataFrame, metadata: &[(String, String)]) -> Result<Vec<u8>, PolarsError> {
    let mut frame = frame.clone();
    let mut bytes = Vec::new();
    let kv = (!metadata.is_empty()).then(|| {
        let mut pairs = vec![(ARROW_SCHEMA_KEY.to_owned(), arrow_schema_with_metadata(&frame, metadata))];
        pairs.extend(metadata.iter().cloned());
        polars_io::parquet::write::KeyValueMetadata::from_static(pairs)
    });
    ParquetWriter::new(&mut bytes)
        .with_compression(ParquetCompression::Zstd(None))
        .with_row_group_size(Some(usize::MAX / 2))
        .with_key_value_metadata(kv)
        .finish(&mut frame)?;
    Ok(bytes)
}

const ARROW_SCHEMA_KEY: &str = "ARROW:schema";

/// The `ARROW:schema` value polars would write for this frame (the IPC schema message,
/// length-prefixed as the legacy format wants, base64), with `metadata` as the schema's
/// custom metadata. Fields convert as polars' writer converts them.
fn arrow_schema_with_metadata(frame: &DataFrame, metadata: &[(String, String)]) -> String {
    use base64::Engine;
    use polars_arrow::datatypes::ArrowSchema;
    use polars_arrow::io::ipc::write::{default_ipc_fields, schema_to_bytes};
    let mut schema: ArrowSchema = frame
        .schema()
        .iter_fields()
        .map(|f| {
            let field = f.dtype().to_arrow_field(f.name().clone(), CompatLevel::newest());
            (field.name.clone(), field)
        })
        .collect();
    // a BTreeMap: sorted by key, so the bytes do not depend on insertion order
    *schema.metadata_mut() = metadata.iter().map(|(k, v)| (k.as_str().into(), v.as_str().into())).collect();
    let message = schema_to_bytes(&schema, &default_ipc_fields(schema.iter_values()), None);
    let mut prefixed = Vec::with_capacity(message.len() + 8);
    prefixed.extend_from_slice(&[255u8, 255, 255, 255]);
    prefixed.extend_from_slice(&(message.len() as u32).to_le_bytes());
    prefixed.extend_from_slice(&message);
    base64::engine::general_purpose::STANDARD.encode(&prefixed)
}

/// The file-level key-value metadata of Parquet bytes, in file order.
pub fn parquet_key_value_metadata(bytes: Vec<u8>) -> Result<Vec<(String, String)>, PolarsError> {
    let mut reader = ParquetReader::new(std::io::Cursor::new(bytes));
    let meta = reader.get_metadata()?;
    Ok(meta
        .key_value_metadata()
        .iter()
        .flatten()
        .map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default()))
        .collect())
}

/// Reads Parquet bytes back into a frame.
pub fn read_parquet(bytes: Vec<u8>) -> Result<DataFrame, PolarsError> {
    ParquetReader::new(std::io::Cursor::new(bytes)).finish()
}

/// Row indices grouped by key, groups in the order their key first appears.
pub fn group_rows<K: PartialEq + Clone>(keys: &[K]) -> Vec<(K, Vec<usize>)> {
    let mut groups: Vec<(K, Vec<usize>)> = Vec::new();
    for (row, key) in keys.iter().enumerate() {
        match groups.iter_mut().rev().find(|(k, _)| k == key) {
            Some((_, rows)) => rows.push(row),
            None => groups.push((key.clone(), vec![row])),
        }
    }
    groups
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decoded_arrow_schema(bytes: Vec<u8>) -> (polars_arrow::datatypes::ArrowSchema, Option<polars_arrow::datatypes::Metadata>) {
        use base64::Engine;
        let kv = parquet_key_value_metadata(bytes).unwrap();
        let value = &kv.iter().find(|(k, _)| k == ARROW_SCHEMA_KEY).expect("ARROW:schema written").1;
        let raw = base64::engine::general_purpose::STANDARD.decode(value).unwrap();
        let (schema, _, metadata) = polars_arrow::io::ipc::read::deserialize_schema(&raw[8..]).unwrap();
        (schema, metadata)
    }

    #[test]
    fn metadata_goes_into_the_file_and_into_the_arrow_schema_as_polars_writes_it() {
        let frame = frame(vec![
            f64s("s_m", vec![0.0, 0.5]),
            i64s("count", vec![1, 2]),
            strs("label", vec!["a".into(), "b".into()]),
            bools("flag", vec![true, false]),
        ])
        .unwrap();
        let pairs = vec![
            ("wheelrail:doc:s_m".to_owned(), "arc length".to_owned()),
            ("wheelrail:unit:s_m".to_owned(), "m".to_owned()),
        ];
        let plain = parquet_bytes(&frame).unwrap();
        let documented = parquet_bytes_with_metadata(&frame, &pairs).unwrap();
        // the file's own pairs, in the order given, after polars' ARROW:schema
        let kv = parquet_key_value_metadata(documented.clone()).unwrap();
        assert_eq!(kv[0].0, ARROW_SCHEMA_KEY);
        assert_eq!(kv[1..], pairs[..]);
        // the same fields as polars' own schema, with the pairs as schema metadata
        let (own, own_meta) = decoded_arrow_schema(plain);
        let (ours, our_meta) = decoded_arrow_schema(documented.clone());
        assert!(own_meta.is_none_or(|m| m.is_empty()));
        assert_eq!(own.iter_values().collect::<Vec<_>>(), ours.iter_values().collect::<Vec<_>>());
        let our_meta = our_meta.unwrap();
        assert_eq!(our_meta.get("wheelrail:unit:s_m").map(|v| v.as_str()), Some("m"));
        // the data reads back unchanged, and the bytes do not vary between writes
        assert!(read_parquet(documented.clone()).unwrap().equals(&frame));
        assert_eq!(parquet_bytes_with_metadata(&frame, &pairs).unwrap(), documented);
    }
}
