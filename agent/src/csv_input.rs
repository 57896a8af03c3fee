//! Reading the CSV inputs of `fuse` and `angles` with errors that name file, line and column.
//!
//! A small, generic reader: open a file (plain or `.gz`), require a set of header columns
//! (any order, extra columns ignored), then pull records one by one and read typed cells
//! by required-column index. Every error carries the file, the 1-based line and, where it
//! applies, the column name, so the CLI can print one line the user can act on.
//!
//! ```ignore
//! let mut csv = CsvReader::open(path, &["t", "segment", "gx"])?;
//! while let Some(rec) = csv.next_record()? {
//!     let t = rec.f64(0)?;          // required column 0 = "t"
//!     let seg = rec.text(1)?;       // required column 1 = "segment"
//!     let gx = rec.opt_f64(2)?;     // empty or NaN -> None
//! }
//! ```

use std::cell::Cell;
use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::rc::Rc;

/// An input error, located in the file.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    // The io error is part of the message (not a `#[source]`), so `{:#}` chains print it once.
    #[error("{path}: cannot read: {error} (check the path and permissions)")]
    Open {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}:{line}: read error: {error} (is the file complete and, for .gz, valid gzip?)")]
    Read {
        path: PathBuf,
        line: usize,
        error: std::io::Error,
    },
    #[error("{path}:1: the file is empty; expected a header line with columns {expected}")]
    Empty { path: PathBuf, expected: String },
    #[error("{path}:1: column '{column}' is missing from the header (expected columns {expected})")]
    MissingColumn {
        path: PathBuf,
        column: String,
        expected: String,
    },
    #[error("{path}:{line}: column '{column}': {message}")]
    Cell {
        path: PathBuf,
        line: usize,
        column: String,
        message: String,
    },
}

/// Counts the bytes pulled from the underlying file (compressed bytes for `.gz`), so a
/// progress bar can be driven by the file size.
struct CountingReader<R> {
    inner: R,
    count: Rc<Cell<u64>>,
}

impl<R: Read> Read for CountingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.count.set(self.count.get() + n as u64);
        Ok(n)
    }
}

/// A CSV file opened for reading with a checked header.
pub struct CsvReader {
    path: PathBuf,
    lines: Box<dyn BufRead>,
    /// For each required column, its index in the file's rows.
    positions: Vec<usize>,
    names: Vec<String>,
    /// 1-based number of the last line read.
    line_no: usize,
    buf: String,
    fields: Vec<(usize, usize)>,
    bytes_read: Rc<Cell<u64>>,
    file_len: u64,
}

/// One data row; cells are read by the index of the column in the `required` list given
/// to [`CsvReader::open`].
pub struct Record<'a> {
    reader: &'a CsvReader,
}

impl CsvReader {
    /// Opens `path` (gzip-decompressed when the name ends in `.gz`) and checks that its
    /// header holds every column of `required`.
    pub fn open(path: &Path, required: &[&str]) -> Result<Self, CsvError> {
        let file = File::open(path).map_err(|error| CsvError::Open {
            path: path.to_path_buf(),
            error,
        })?;
        let file_len = file.metadata().map(|m| m.len()).unwrap_or(0);
        let bytes_read = Rc::new(Cell::new(0));
        let counting = CountingReader {
            inner: file,
            count: Rc::clone(&bytes_read),
        };
        let is_gz = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("gz"));
        let lines: Box<dyn BufRead> = if is_gz {
            Box::new(BufReader::with_capacity(
                1 << 16,
                flate2::read::MultiGzDecoder::new(BufReader::new(counting)),
            ))
        } else {
            Box::new(BufReader::with_capacity(1 << 16, counting))
        };
        let mut reader = CsvReader {
            path: path.to_path_buf(),
            lines,
            positions: Vec::new(),
            names: required.iter().map(|s| s.to_string()).collect(),
            line_no: 0,
            buf: String::new(),
            fields: Vec::new(),
            bytes_read,
            file_len,
        };
        let expected = required.join(",");
        if !reader.read_line()? {
            return Err(CsvError::Empty {
                path: reader.path.clone(),
                expected,
            });
        }
        let header: Vec<String> = reader
            .buf
            .trim_start_matches('\u{feff}')
            .split(',')
            .map(|s| s.trim().to_string())
            .collect();
        for name in required {
            match header.iter().position(|h| h == name) {
                Some(i) => reader.positions.push(i),
                None => {
                    return Err(CsvError::MissingColumn {
                        path: reader.path.clone(),
                        column: name.to_string(),
                        expected,
                    });
                }
            }
        }
        Ok(reader)
    }

    /// The file being read.
    #[allow(dead_code)] // part of the shared reader API (angles.rs)
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file on disk in bytes (compressed size for `.gz`).
    pub fn file_len(&self) -> u64 {
        self.file_len
    }

    /// Bytes consumed from the file so far (for progress display).
    pub fn bytes_read(&self) -> u64 {
        self.bytes_read.get()
    }

    /// Reads one physical line into `buf` (without the line ending). Returns false at end.
    fn read_line(&mut self) -> Result<bool, CsvError> {
        self.buf.clear();
        let n = self
            .lines
            .read_line(&mut self.buf)
            .map_err(|error| CsvError::Read {
                path: self.path.clone(),
                line: self.line_no + 1,
                error,
            })?;
        if n == 0 {
            return Ok(false);
        }
        self.line_no += 1;
        while self.buf.ends_with('\n') || self.buf.ends_with('\r') {
            self.buf.pop();
        }
        Ok(true)
    }

    /// The next data row, or `None` at the end of the file. Blank lines are skipped.
    pub fn next_record(&mut self) -> Result<Option<Record<'_>>, CsvError> {
        loop {
            if !self.read_line()? {
                return Ok(None);
            }
            if !self.buf.trim().is_empty() {
                break;
            }
        }
        self.fields.clear();
        let mut start = 0;
        for (i, c) in self.buf.char_indices() {
            if c == ',' {
                self.fields.push((start, i));
                start = i + 1;
            }
        }
        self.fields.push((start, self.buf.len()));
        Ok(Some(Record { reader: self }))
    }
}

impl Record<'_> {
    /// 1-based line number of this row in the file.
    #[allow(dead_code)] // part of the shared reader API (angles.rs)
    pub fn line(&self) -> usize {
        self.reader.line_no
    }

    /// Name of required column `col`.
    pub fn column_name(&self, col: usize) -> &str {
        self.reader.names.get(col).map_or("?", String::as_str)
    }

    /// An error about required column `col` of this row.
    pub fn cell_error(&self, col: usize, message: impl Into<String>) -> CsvError {
        CsvError::Cell {
            path: self.reader.path.clone(),
            line: self.reader.line_no,
            column: self.column_name(col).to_string(),
            message: message.into(),
        }
    }

    /// The trimmed text of required column `col` (an error if the row is too short).
    pub fn text(&self, col: usize) -> Result<&str, CsvError> {
        let missing = || {
            self.cell_error(
                col,
                format!(
                    "missing cell: the row has {} fields, fewer than the header",
                    self.reader.fields.len()
                ),
            )
        };
        let pos = *self.reader.positions.get(col).ok_or_else(missing)?;
        let &(a, b) = self.reader.fields.get(pos).ok_or_else(missing)?;
        Ok(self.reader.buf[a..b].trim())
    }

    /// A required, finite number.
    pub fn f64(&self, col: usize) -> Result<f64, CsvError> {
        match self.opt_f64(col)? {
            Some(v) => Ok(v),
            None => Err(self.cell_error(col, "empty or NaN, but a number is required here")),
        }
    }

    /// An optional number: an empty cell or `nan` gives `None`; infinities are rejected.
    pub fn opt_f64(&self, col: usize) -> Result<Option<f64>, CsvError> {
        let s = self.text(col)?;
        if s.is_empty() {
            return Ok(None);
        }
        let v: f64 = s
            .parse()
            .map_err(|_| self.cell_error(col, format!("cannot parse '{s}' as a number")))?;
        if v.is_nan() {
            Ok(None)
        } else if v.is_infinite() {
            Err(self.cell_error(col, format!("'{s}' is not a finite number")))
        } else {
            Ok(Some(v))
        }
    }
}

/// Checks that time does not go backwards; returns an error naming the row and column.
pub fn check_time_order(
    rec: &Record<'_>,
    col: usize,
    previous_s: Option<f64>,
    t_s: f64,
) -> Result<(), CsvError> {
    match previous_s {
        Some(prev) if t_s < prev => Err(rec.cell_error(
            col,
            format!("time decreases ({t_s} after {prev}); rows must be in time order"),
        )),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> PathBuf {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn reads_columns_in_any_order_with_optional_cells() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "a.csv",
            "b,extra,a,seg\n1.5,x,2,thorax\n,y,nan, hand \n",
        );
        let mut r = CsvReader::open(&p, &["a", "b", "seg"]).unwrap();
        let rec = r.next_record().unwrap().unwrap();
        assert_eq!(rec.f64(0).unwrap(), 2.0);
        assert_eq!(rec.f64(1).unwrap(), 1.5);
        assert_eq!(rec.text(2).unwrap(), "thorax");
        let rec = r.next_record().unwrap().unwrap();
        assert_eq!(rec.line(), 3);
        assert_eq!(rec.opt_f64(0).unwrap(), None);
        assert_eq!(rec.opt_f64(1).unwrap(), None);
        assert_eq!(rec.text(2).unwrap(), "hand");
        let msg = rec.f64(1).unwrap_err().to_string();
        assert!(msg.contains("a.csv:3") && msg.contains("'b'"), "{msg}");
        assert!(r.next_record().unwrap().is_none());
    }

    #[test]
    fn errors_name_file_line_and_column() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "bad.csv", "t,gx\n0,1\n0.1,abc\n");
        let mut r = CsvReader::open(&p, &["t", "gx"]).unwrap();
        r.next_record().unwrap().unwrap().f64(1).unwrap();
        let msg = r
            .next_record()
            .unwrap()
            .unwrap()
            .f64(1)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("bad.csv:3: column 'gx'") && msg.contains("abc"),
            "{msg}"
        );

        let e = match CsvReader::open(&p, &["t", "gy"]) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("missing column accepted"),
        };
        assert!(e.contains("bad.csv:1") && e.contains("'gy'"), "{e}");

        let short = write(&dir, "short.csv", "t,gx\n0\n");
        let mut r = CsvReader::open(&short, &["t", "gx"]).unwrap();
        let msg = r
            .next_record()
            .unwrap()
            .unwrap()
            .f64(1)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("short.csv:2: column 'gx'"), "{msg}");
    }

    #[test]
    fn reads_gzip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.csv.gz");
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        enc.write_all(b"t\n0.5\n").unwrap();
        std::fs::write(&p, enc.finish().unwrap()).unwrap();
        let mut r = CsvReader::open(&p, &["t"]).unwrap();
        assert_eq!(r.next_record().unwrap().unwrap().f64(0).unwrap(), 0.5);
    }

    /// Reads a whole file the way `fuse`/`angles` do: every cell of every record as f64,
    /// text and optional f64. Returns the error messages (the reader stops at the first
    /// read error, as the commands do).
    fn read_all(path: &Path, required: &[&str]) -> Vec<String> {
        let mut errors = Vec::new();
        let mut r = match CsvReader::open(path, required) {
            Ok(r) => r,
            Err(e) => return vec![e.to_string()],
        };
        loop {
            match r.next_record() {
                Ok(Some(rec)) => {
                    for col in 0..required.len() {
                        for e in [
                            rec.f64(col).err(),
                            rec.opt_f64(col).err(),
                            rec.text(col).err(),
                        ]
                        .into_iter()
                        .flatten()
                        {
                            errors.push(e.to_string());
                        }
                    }
                }
                Ok(None) => return errors,
                Err(e) => {
                    errors.push(e.to_string());
                    return errors;
                }
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 200, failure_persistence: None, ..Default::default()
        })]

        /// Arbitrary bytes (including invalid UTF-8, NULs, huge lines) never panic or hang;
        /// every error names the file and a line.
        #[test]
        fn random_bytes_give_located_errors_never_a_panic(
            bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..4096),
            gz in proptest::prelude::any::<bool>(),
        ) {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join(if gz { "r.csv.gz" } else { "r.csv" });
            std::fs::write(&p, &bytes).unwrap();
            for e in read_all(&p, &["t", "gx", "segment"]) {
                proptest::prop_assert!(e.contains("r.csv"), "{}", e);
            }
        }

        /// A valid file with random byte edits: each error names file, line and (for a
        /// cell) the column, and the line is within the file.
        #[test]
        fn mutated_valid_files_give_located_errors(
            edits in proptest::collection::vec(
                (proptest::prelude::any::<usize>(), proptest::prelude::any::<u8>()), 1..12),
            truncate in proptest::option::of(proptest::prelude::any::<usize>()),
        ) {
            let mut text = String::from("t,segment,gx,gy\n");
            for i in 0..40 {
                text.push_str(&format!("{}.{},forearm,{}.5,-{}e-3\n", i / 10, i % 10, i, i));
            }
            let mut bytes = text.into_bytes();
            for (at, b) in &edits {
                let i = at % bytes.len();
                bytes[i] = *b;
            }
            if let Some(n) = truncate {
                bytes.truncate(n % (bytes.len() + 1));
            }
            let lines = bytes.split(|b| *b == b'\n').count();
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("m.csv");
            std::fs::write(&p, &bytes).unwrap();
            for e in read_all(&p, &["t", "gx", "segment"]) {
                let located = e.split(':').nth(1).and_then(|l| l.parse::<usize>().ok());
                proptest::prop_assert!(e.contains("m.csv"), "{}", e);
                if let Some(line) = located {
                    proptest::prop_assert!(line >= 1 && line <= lines.max(1), "{} ({} lines)", e, lines);
                }
            }
        }
    }
}
