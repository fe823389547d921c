//! A small table written as one Parquet file with the low-level column writer (no Arrow).
//!
//! Columns are required scalars (int64, float32, float64, UTF-8 strings) or required lists of
//! float32 or strings, in the standard three-level LIST layout (`<name> (LIST) { repeated
//! group list { required <type> element } }`), which pyarrow reads as `list<item>`. One row
//! group, zstd pages.

use std::{path::Path, sync::Arc};

use parquet::{
    basic::{Compression, ConvertedType, LogicalType, Repetition, Type as Physical},
    data_type::{ByteArray, ByteArrayType, DoubleType, FloatType, Int64Type},
    file::{metadata::KeyValue, properties::WriterProperties, writer::SerializedFileWriter},
    schema::types::Type,
};

use super::DatasetError;

/// One column's values, one entry (or one list) per row.
#[derive(Debug, Clone)]
pub(crate) enum Column {
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    Str(Vec<String>),
    /// Every row a list of `width` values (`values.len() = rows × width`).
    ListF32 {
        values: Vec<f32>,
        width: usize,
    },
    /// One list of strings per row.
    ListStr(Vec<Vec<String>>),
}

impl Column {
    fn rows(&self) -> usize {
        match self {
            Column::I64(v) => v.len(),
            Column::F32(v) => v.len(),
            Column::F64(v) => v.len(),
            Column::Str(v) => v.len(),
            Column::ListF32 { values, width } => values.len().checked_div(*width).unwrap_or(0),
            Column::ListStr(v) => v.len(),
        }
    }

    fn schema(&self, name: &str) -> parquet::errors::Result<Type> {
        let leaf = |physical: Physical, name: &str, string: bool| {
            let b =
                Type::primitive_type_builder(name, physical).with_repetition(Repetition::REQUIRED);
            if string {
                b.with_logical_type(Some(LogicalType::String))
                    .with_converted_type(ConvertedType::UTF8)
                    .build()
            } else {
                b.build()
            }
        };
        let list = |element: Type| -> parquet::errors::Result<Type> {
            let inner = Type::group_type_builder("list")
                .with_repetition(Repetition::REPEATED)
                .with_fields(vec![Arc::new(element)])
                .build()?;
            Type::group_type_builder(name)
                .with_repetition(Repetition::REQUIRED)
                .with_logical_type(Some(LogicalType::List))
                .with_converted_type(ConvertedType::LIST)
                .with_fields(vec![Arc::new(inner)])
                .build()
        };
        match self {
            Column::I64(_) => leaf(Physical::INT64, name, false),
            Column::F32(_) => leaf(Physical::FLOAT, name, false),
            Column::F64(_) => leaf(Physical::DOUBLE, name, false),
            Column::Str(_) => leaf(Physical::BYTE_ARRAY, name, true),
            Column::ListF32 { .. } => list(leaf(Physical::FLOAT, "element", false)?),
            Column::ListStr(_) => list(leaf(Physical::BYTE_ARRAY, "element", true)?),
        }
    }
}

/// Named columns of equal length.
#[derive(Debug, Default)]
pub(crate) struct Table {
    pub(super) columns: Vec<(String, Column)>,
}

impl Table {
    pub(super) fn push(&mut self, name: impl Into<String>, column: Column) {
        self.columns.push((name.into(), column));
    }

    /// Writes the table to `path` (a new file), with `metadata` as file key-value metadata.
    pub(super) fn write(
        &self,
        path: &Path,
        metadata: Vec<(String, String)>,
    ) -> Result<(), DatasetError> {
        self.write_inner(path, metadata)
            .map_err(|e| DatasetError::write(path, e))
    }

    fn write_inner(
        &self,
        path: &Path,
        metadata: Vec<(String, String)>,
    ) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        let rows = self.columns.first().map_or(0, |(_, c)| c.rows());
        if let Some((name, c)) = self.columns.iter().find(|(_, c)| c.rows() != rows) {
            return Err(format!("column {name} has {} rows, not {rows}", c.rows()).into());
        }
        let fields = self
            .columns
            .iter()
            .map(|(name, c)| c.schema(name).map(Arc::new))
            .collect::<Result<Vec<_>, _>>()?;
        let schema = Type::group_type_builder("schema")
            .with_fields(fields)
            .build()?;
        let kv = metadata
            .into_iter()
            .map(|(k, v)| KeyValue::new(k, v))
            .collect();
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(Default::default()))
            .set_key_value_metadata(Some(kv))
            .build();
        let file = std::fs::File::create(path)?;
        let mut writer = SerializedFileWriter::new(
            std::io::BufWriter::new(file),
            Arc::new(schema),
            Arc::new(props),
        )?;
        let mut group = writer.next_row_group()?;
        for (_, column) in &self.columns {
            let Some(mut w) = group.next_column()? else {
                return Err("the writer ran out of columns".into());
            };
            match column {
                Column::I64(v) => {
                    w.typed::<Int64Type>().write_batch(v, None, None)?;
                }
                Column::F32(v) => {
                    w.typed::<FloatType>().write_batch(v, None, None)?;
                }
                Column::F64(v) => {
                    w.typed::<DoubleType>().write_batch(v, None, None)?;
                }
                Column::Str(v) => {
                    let v: Vec<ByteArray> = v.iter().map(|s| ByteArray::from(s.as_str())).collect();
                    w.typed::<ByteArrayType>().write_batch(&v, None, None)?;
                }
                Column::ListF32 { values, width } => {
                    let (def, rep) = levels(std::iter::repeat_n(*width, rows));
                    w.typed::<FloatType>()
                        .write_batch(values, Some(&def), Some(&rep))?;
                }
                Column::ListStr(lists) => {
                    let (def, rep) = levels(lists.iter().map(Vec::len));
                    let v: Vec<ByteArray> = lists
                        .iter()
                        .flatten()
                        .map(|s| ByteArray::from(s.as_str()))
                        .collect();
                    w.typed::<ByteArrayType>()
                        .write_batch(&v, Some(&def), Some(&rep))?;
                }
            }
            w.close()?;
        }
        group.close()?;
        let mut out = writer.into_inner()?;
        std::io::Write::flush(&mut out)?;
        out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        Ok(())
    }
}

/// Definition and repetition levels of required lists of these lengths: a value is at
/// definition level 1; an empty list is one entry at level 0.
fn levels(lengths: impl Iterator<Item = usize>) -> (Vec<i16>, Vec<i16>) {
    let (mut def, mut rep) = (Vec::new(), Vec::new());
    for n in lengths {
        if n == 0 {
            def.push(0);
            rep.push(0);
        }
        for i in 0..n {
            def.push(1);
            rep.push(i16::from(i > 0));
        }
    }
    (def, rep)
}
