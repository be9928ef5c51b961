//! Parquet tables in the layout Hugging Face `datasets` (and so LeRobot) reads: plain arrow
//! columns, fixed-size float lists for vectors, `{bytes, path}` structs for images, and the
//! `huggingface` / `pandas` schema metadata those libraries take their feature types from.
//!
//! Written with polars' arrow and parquet layers rather than a DataFrame: the image struct needs
//! no polars-core feature that way. No `ARROW:schema` key is written, so readers infer plain
//! arrow types (binary, string, list) from the parquet schema, as in the files pyarrow writes
//! for LeRobot, rather than polars' own (view) types.

use std::cell::Cell;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::Arc;

use anyhow::{Context, Result, ensure};
use polars_arrow::array::{
    Array, BinaryArray, FixedSizeListArray, ListArray, PrimitiveArray, StructArray, Utf8Array,
};
use polars_arrow::datatypes::{ArrowDataType, ArrowSchema, Field};
use polars_arrow::offset::OffsetsBuffer;
use polars_arrow::record_batch::RecordBatchT;
use polars_parquet::write::{
    CompressionOptions, Encoding, FileWriter, KeyValue, RowGroupIterator, StatisticsOptions,
    Version, WriteOptions,
};

/// One named column of a table.
pub struct Column {
    field: Field,
    array: Box<dyn Array>,
}

/// Fields are nullable, as `datasets` and pandas write them; no value is ever null.
fn field(name: &str, dtype: ArrowDataType) -> Field {
    Field::new(name.into(), dtype, true)
}

impl Column {
    pub fn i64(name: &str, values: Vec<i64>) -> Self {
        Column {
            field: field(name, ArrowDataType::Int64),
            array: PrimitiveArray::from_vec(values).boxed(),
        }
    }

    pub fn f32(name: &str, values: Vec<f32>) -> Self {
        Column {
            field: field(name, ArrowDataType::Float32),
            array: PrimitiveArray::from_vec(values).boxed(),
        }
    }

    pub fn strings(name: &str, values: &[String]) -> Self {
        Column {
            field: field(name, ArrowDataType::LargeUtf8),
            array: Utf8Array::<i64>::from_slice(values).boxed(),
        }
    }

    /// Rows of `width` floats each, taken in order from `values` (a `Sequence(float32, width)`).
    pub fn f32_rows(name: &str, width: usize, values: Vec<f32>) -> Self {
        let item = field("item", ArrowDataType::Float32);
        let dtype = ArrowDataType::FixedSizeList(Box::new(item), width);
        let rows = values.len().checked_div(width).unwrap_or(0);
        let array = FixedSizeListArray::new(
            dtype.clone(),
            rows,
            PrimitiveArray::from_vec(values).boxed(),
            None,
        );
        Column { field: field(name, dtype), array: array.boxed() }
    }

    /// A list of strings per row (the episodes table's `tasks`).
    pub fn string_lists(name: &str, rows: &[Vec<String>]) -> Result<Self> {
        let item = field("item", ArrowDataType::LargeUtf8);
        let dtype = ArrowDataType::LargeList(Box::new(item));
        let flat: Vec<&String> = rows.iter().flatten().collect();
        let offsets = OffsetsBuffer::try_from(
            std::iter::once(0)
                .chain(rows.iter().scan(0i64, |end, r| {
                    *end += r.len() as i64;
                    Some(*end)
                }))
                .collect::<Vec<i64>>(),
        )?;
        let values = Utf8Array::<i64>::from_slice(flat).boxed();
        let array = ListArray::<i64>::try_new(dtype.clone(), offsets, values, None)?;
        Ok(Column { field: field(name, dtype), array: array.boxed() })
    }

    /// Encoded images as `datasets.Image` stores them: a struct of the file's bytes and a path.
    pub fn images(name: &str, pngs: &[Vec<u8>], paths: &[String]) -> Result<Self> {
        let dtype = ArrowDataType::Struct(vec![
            field("bytes", ArrowDataType::LargeBinary),
            field("path", ArrowDataType::LargeUtf8),
        ]);
        let values = vec![
            BinaryArray::<i64>::from_slice(pngs).boxed(),
            Utf8Array::<i64>::from_slice(paths).boxed(),
        ];
        let array = StructArray::try_new(dtype.clone(), pngs.len(), values, None)?;
        Ok(Column { field: field(name, dtype), array: array.boxed() })
    }
}

/// One parquet file written row group by row group, its schema fixed by the first group.
pub struct TableWriter {
    path: PathBuf,
    writer: Option<FileWriter<Counting<BufWriter<File>>>>,
    schema: Option<ArrowSchema>,
    /// Bytes handed to the file so far, shared with the writer's sink.
    written: Rc<Cell<u64>>,
}

const OPTIONS: WriteOptions = WriteOptions {
    // Column statistics would copy the largest and smallest PNG into the footer.
    statistics: StatisticsOptions {
        min_value: false,
        max_value: false,
        distinct_count: false,
        null_count: false,
        binary_statistics_truncate_length: None,
    },
    version: Version::V1,
    compression: CompressionOptions::Snappy,
    data_page_size: None,
};

impl TableWriter {
    pub fn new(path: &Path) -> Self {
        TableWriter { path: path.to_path_buf(), writer: None, schema: None, written: Rc::default() }
    }

    /// Appends `columns` (equal lengths, the same names and types every call) as one row group.
    pub fn write(&mut self, columns: Vec<Column>) -> Result<()> {
        let rows = columns.first().map_or(0, |c| c.array.len());
        let (fields, arrays): (Vec<Field>, Vec<Box<dyn Array>>) =
            columns.into_iter().map(|c| (c.field, c.array)).unzip();
        let schema = ArrowSchema::from_iter(fields);
        match &self.schema {
            Some(first) => ensure!(
                *first == schema,
                "{}: a row group's columns differ from the first's",
                self.path.display()
            ),
            None => {
                let file = File::create(&self.path)
                    .with_context(|| format!("creating {}", self.path.display()))?;
                let sink = Counting { inner: BufWriter::new(file), written: self.written.clone() };
                self.writer = Some(FileWriter::try_new(sink, schema.clone(), OPTIONS)?);
                self.schema = Some(schema.clone());
            }
        }
        let encodings = schema
            .iter_values()
            .map(|f| vec![Encoding::Plain; leaves(&f.dtype)])
            .collect::<Vec<_>>();
        let batch = RecordBatchT::try_new(rows, Arc::new(schema.clone()), arrays)?;
        let groups = RowGroupIterator::try_new(
            std::iter::once(Ok(batch)),
            &schema,
            OPTIONS,
            encodings.into(),
        )?;
        let writer = self.writer.as_mut().expect("created with the schema");
        for group in groups {
            writer
                .write(rows as u64, group?)
                .with_context(|| format!("writing {}", self.path.display()))?;
        }
        Ok(())
    }

    /// Bytes written so far (row groups only; the footer comes with `finish`).
    pub fn bytes(&self) -> u64 {
        self.written.get()
    }

    /// Writes the footer with `metadata` (key, JSON value) and flushes the file to disk.
    pub fn finish(self, metadata: Vec<(String, String)>) -> Result<()> {
        let path = self.path.display().to_string();
        let mut writer = self.writer.with_context(|| format!("{path}: no rows to write"))?;
        let kv = metadata.into_iter().map(|(key, value)| KeyValue { key, value: Some(value) });
        writer.end(Some(kv.collect())).with_context(|| format!("writing {path}'s footer"))?;
        let file = writer.into_inner().inner.into_inner().map_err(|e| e.into_error())?;
        file.sync_all().with_context(|| format!("syncing {path}"))
    }
}

/// Parquet leaf columns under an arrow type (one per primitive inside structs and lists).
fn leaves(dtype: &ArrowDataType) -> usize {
    match dtype {
        ArrowDataType::Struct(fields) => fields.iter().map(|f| leaves(&f.dtype)).sum(),
        ArrowDataType::LargeList(item) | ArrowDataType::FixedSizeList(item, _) => {
            leaves(&item.dtype)
        }
        _ => 1,
    }
}

/// Counts what reaches the file, so that data files can roll over at LeRobot's size limit.
struct Counting<W> {
    inner: W,
    written: Rc<Cell<u64>>,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.written.set(self.written.get() + n as u64);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}
