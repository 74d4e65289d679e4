//! The Parquet side of the converter: typed, REQUIRED columns from the flattened JSON values.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, bail};
use parquet::basic::{Compression, IntType, LogicalType, Repetition, Type as PhysicalType};
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::Type;
use serde_json::Value;

/// The type a column is written as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Int,
    /// Integers some of which exceed `i64::MAX` (the `u64::MAX` "none" markers of seq fields):
    /// INT64 with the unsigned 64-bit logical type, which pandas and polars read as uint64.
    UInt,
    Float,
    Bool,
    Text,
}

/// The recorder's spelling of a non-finite float (`osl_record::record::Num`).
fn non_finite(s: &str) -> Option<f64> {
    match s {
        "NaN" => Some(f64::NAN),
        "Infinity" => Some(f64::INFINITY),
        "-Infinity" => Some(f64::NEG_INFINITY),
        _ => None,
    }
}

fn as_f64(v: &Value) -> Option<f64> {
    match v {
        Value::Number(n) => n.as_f64(),
        Value::String(s) => non_finite(s),
        _ => None,
    }
}

/// The narrowest kind every value of column `c` fits. A column of only non-finite markers is a
/// float column.
fn kind(rows: &[Vec<Value>], c: usize) -> Kind {
    let col = || rows.iter().map(|r| &r[c]);
    if col().all(Value::is_i64) && col().any(Value::is_number) {
        Kind::Int
    } else if col().all(Value::is_u64) && col().any(Value::is_number) {
        Kind::UInt
    } else if col().all(|v| as_f64(v).is_some()) {
        Kind::Float
    } else if col().all(Value::is_boolean) {
        Kind::Bool
    } else {
        Kind::Text
    }
}

/// Writes the table to `path` (through a temporary name, so a failure never leaves a partial
/// file under the real one); returns the number of rows. Without rows, the columns are typed
/// from `template` (a blank message) when given, else as floats.
pub fn write(
    path: &Path,
    header: &[String],
    rows: Vec<Vec<Value>>,
    template: Option<Vec<Value>>,
) -> anyhow::Result<usize> {
    let typing = match (&template, rows.is_empty()) {
        (Some(t), true) => std::slice::from_ref(t),
        _ => rows.as_slice(),
    };
    let kinds: Vec<Kind> = (0..header.len()).map(|c| kind(typing, c)).collect();
    let fields = header
        .iter()
        .zip(&kinds)
        .map(|(name, k)| {
            let (t, logical) = match k {
                Kind::Int => (PhysicalType::INT64, None),
                Kind::UInt => (
                    PhysicalType::INT64,
                    Some(LogicalType::Integer(IntType {
                        bit_width: 64,
                        is_signed: false,
                    })),
                ),
                Kind::Float => (PhysicalType::DOUBLE, None),
                Kind::Bool => (PhysicalType::BOOLEAN, None),
                Kind::Text => (PhysicalType::BYTE_ARRAY, Some(LogicalType::String)),
            };
            Type::primitive_type_builder(name, t)
                .with_repetition(Repetition::REQUIRED)
                .with_logical_type(logical)
                .build()
                .map(Arc::new)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let schema = Arc::new(
        Type::group_type_builder("osl_topic")
            .with_fields(fields)
            .build()?,
    );
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let tmp = path.with_extension("parquet.tmp");
    let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut w = SerializedFileWriter::new(file, schema, Arc::new(props))?;
    let mut rg = w.next_row_group()?;
    let mut c = 0usize;
    while let Some(mut cw) = rg.next_column()? {
        let col = rows.iter().map(|r| &r[c]);
        match (cw.untyped(), kinds[c]) {
            (ColumnWriter::Int64ColumnWriter(w), Kind::Int) => {
                let v: Vec<i64> = col
                    .map(|v| {
                        v.as_i64()
                            .with_context(|| format!("column `{}`: {v} is not an INT64", header[c]))
                    })
                    .collect::<anyhow::Result<_>>()?;
                w.write_batch(&v, None, None)?;
            }
            (ColumnWriter::Int64ColumnWriter(w), Kind::UInt) => {
                // Parquet stores unsigned 64-bit values in INT64's bits.
                let v: Vec<i64> = col.map(|v| v.as_u64().map_or(0, |x| x as i64)).collect();
                w.write_batch(&v, None, None)?;
            }
            (ColumnWriter::DoubleColumnWriter(w), Kind::Float) => {
                let v: Vec<f64> = col.map(|v| as_f64(v).unwrap_or(f64::NAN)).collect();
                w.write_batch(&v, None, None)?;
            }
            (ColumnWriter::BoolColumnWriter(w), Kind::Bool) => {
                let v: Vec<bool> = col.map(|v| v.as_bool().unwrap_or(false)).collect();
                w.write_batch(&v, None, None)?;
            }
            (ColumnWriter::ByteArrayColumnWriter(w), Kind::Text) => {
                let v: Vec<ByteArray> = col
                    .map(|v| match v {
                        Value::String(s) => ByteArray::from(s.as_str()),
                        other => ByteArray::from(other.to_string().as_str()),
                    })
                    .collect();
                w.write_batch(&v, None, None)?;
            }
            _ => bail!("column `{}`: writer and schema disagree", header[c]),
        }
        cw.close()?;
        c += 1;
    }
    rg.close()?;
    w.close()?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(rows.len())
}
