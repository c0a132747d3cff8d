//! Weight sources: tensors fetched by PyTorch state_dict name, candle `VarBuilder` style.
//!
//! [`Weights`] carries a name prefix (`weights.pp("head.blocks.0")`) and a shared list of
//! problems. Every `get` checks shape, dtype (f32 only) and finiteness; on a problem it
//! records a [`LoadIssue`] and returns zeros of the expected shape so construction can go
//! on and find the *other* problems too. Build a model inside [`Weights::build`] (or call
//! [`Weights::finish`] after building): it turns the collected problems into one
//! [`Error::Weights`] listing all of them, so a zero placeholder never escapes.

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use safetensors::tensor::{Dtype, Metadata, SafeTensors};

use crate::error::{Error, LoadIssue, LoadIssues, Result};
use crate::tensor::Matrix;

/// What a source returns for one name: a float32 tensor, or the dtype it holds instead.
#[derive(Debug, Clone, PartialEq)]
pub enum Fetched {
    /// Float32 data in row-major order, with its shape.
    F32 {
        /// Shape as stored.
        shape: Vec<usize>,
        /// Row-major values.
        data: Vec<f32>,
    },
    /// The tensor exists but is not float32.
    OtherDtype {
        /// Shape as stored.
        shape: Vec<usize>,
        /// Dtype name, e.g. `BF16`.
        dtype: String,
    },
}

/// A store of named tensors (a safetensors file, an in-memory map, ...).
pub trait WeightSource {
    /// The tensor called `name`, or `None` if there is none.
    fn fetch(&self, name: &str) -> Option<Fetched>;
    /// All tensor names (for reporting unused tensors).
    fn names(&self) -> Vec<String>;
    /// Shape and dtype name stored under `name`, without copying its values (sources
    /// that index their tensors override it; the default fetches).
    fn stored(&self, name: &str) -> Option<(Vec<usize>, String)> {
        self.fetch(name).map(|f| match f {
            Fetched::F32 { shape, .. } => (shape, "F32".to_owned()),
            Fetched::OtherDtype { shape, dtype } => (shape, dtype),
        })
    }
}

/// Every problem of `specs` in `source`, in spec order: a tensor missing, stored with
/// another dtype than F32 or another shape, from the stored shapes alone; with `values`,
/// also the NaN/Inf count of each tensor whose shape matches (read from the source, so
/// bounded by what it holds). Checked before any zero placeholder of an expected shape is
/// allocated, so a file's header cannot make a load allocate what the file does not
/// hold (docs/reliability.md, "Fuzzing").
pub fn check_specs<S: WeightSource + ?Sized>(
    source: &S,
    specs: &[(String, Vec<usize>)],
    values: bool,
) -> Vec<LoadIssue> {
    let mut issues = Vec::new();
    for (name, shape) in specs {
        match source.stored(name) {
            None => issues.push(LoadIssue::Missing {
                name: name.clone(),
                expected: shape.clone(),
            }),
            Some((_, dtype)) if dtype != "F32" => issues.push(LoadIssue::WrongDtype {
                name: name.clone(),
                found: dtype,
            }),
            Some((found, _)) if &found != shape => issues.push(LoadIssue::WrongShape {
                name: name.clone(),
                expected: shape.clone(),
                found,
            }),
            Some(_) if values => {
                if let Some(Fetched::F32 { data, .. }) = source.fetch(name) {
                    let count = data.iter().filter(|v| !v.is_finite()).count();
                    if count > 0 {
                        issues.push(LoadIssue::NonFinite {
                            name: name.clone(),
                            count,
                        });
                    }
                }
            }
            Some(_) => {}
        }
    }
    issues
}

/// An in-memory source, for tests and programmatic models.
#[derive(Debug, Clone, Default)]
pub struct MapSource {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl MapSource {
    /// An empty map.
    pub fn new() -> Self {
        Self::default()
    }

    /// Inserts `name` with `shape` and row-major `data`; errors if the sizes disagree.
    pub fn insert(
        &mut self,
        name: impl Into<String>,
        shape: &[usize],
        data: Vec<f32>,
    ) -> Result<()> {
        let name = name.into();
        let numel: usize = shape.iter().product();
        if numel != data.len() {
            return Err(Error::Shape {
                op: format!("MapSource::insert({name})"),
                expected: format!("{numel} values for {shape:?}"),
                got: format!("{} values", data.len()),
            });
        }
        self.tensors.insert(name, (shape.to_vec(), data));
        Ok(())
    }

    /// Removes `name`, returning whether it was there.
    pub fn remove(&mut self, name: &str) -> bool {
        self.tensors.remove(name).is_some()
    }
}

impl WeightSource for MapSource {
    fn fetch(&self, name: &str) -> Option<Fetched> {
        self.tensors.get(name).map(|(shape, data)| Fetched::F32 {
            shape: shape.clone(),
            data: data.clone(),
        })
    }

    fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.tensors.keys().cloned().collect();
        v.sort();
        v
    }

    fn stored(&self, name: &str) -> Option<(Vec<usize>, String)> {
        self.tensors
            .get(name)
            .map(|(shape, _)| (shape.clone(), "F32".to_owned()))
    }
}

/// dtype, shape and byte range (relative to the data section) of one stored tensor.
type IndexEntry = (Dtype, Vec<usize>, (usize, usize));

/// A memory-mapped `.safetensors` file (values are copied out once per fetched tensor,
/// which also handles unaligned data).
pub struct SafetensorsFile {
    path: PathBuf,
    mmap: memmap2::Mmap,
    data_start: usize,
    index: HashMap<String, IndexEntry>,
    metadata: HashMap<String, String>,
}

impl std::fmt::Debug for SafetensorsFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SafetensorsFile")
            .field("path", &self.path)
            .field("tensors", &self.index.len())
            .finish()
    }
}

impl SafetensorsFile {
    /// Opens and validates `path` (header, offsets); tensors are read on `fetch`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let io = |source| Error::Io {
            path: path.clone(),
            source,
        };
        let file = std::fs::File::open(&path).map_err(io)?;
        // SAFETY: the file is opened read-only; we only read through the map. Another
        // process truncating it while mapped is outside what we can guard against.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
        let fmt = |e: safetensors::SafeTensorError| Error::Format {
            path: path.clone(),
            reason: e.to_string(),
        };
        // `deserialize` validates offsets against the buffer length.
        SafeTensors::deserialize(&mmap).map_err(fmt)?;
        let (header_len, meta): (usize, Metadata) =
            SafeTensors::read_metadata(&mmap).map_err(fmt)?;
        let index = meta
            .tensors()
            .into_iter()
            .map(|(name, info)| (name, (info.dtype, info.shape.clone(), info.data_offsets)))
            .collect();
        let metadata = meta.metadata().clone().unwrap_or_default();
        Ok(Self {
            path,
            data_start: 8 + header_len,
            mmap,
            index,
            metadata,
        })
    }

    /// The `__metadata__` string map (empty if the file has none).
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl WeightSource for SafetensorsFile {
    fn fetch(&self, name: &str) -> Option<Fetched> {
        let (dtype, shape, (s, e)) = self.index.get(name)?;
        if *dtype != Dtype::F32 {
            return Some(Fetched::OtherDtype {
                shape: shape.clone(),
                dtype: format!("{dtype:?}"),
            });
        }
        let bytes = self.mmap.get(self.data_start + s..self.data_start + e)?;
        let data = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Some(Fetched::F32 {
            shape: shape.clone(),
            data,
        })
    }

    fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.index.keys().cloned().collect();
        v.sort();
        v
    }

    fn stored(&self, name: &str) -> Option<(Vec<usize>, String)> {
        self.index
            .get(name)
            .map(|(dtype, shape, _)| (shape.clone(), format!("{dtype:?}")))
    }
}

/// A prefixed view of a weight source that collects every problem (see module docs).
#[derive(Clone)]
pub struct Weights {
    source: Rc<dyn WeightSource>,
    prefix: String,
    issues: Rc<RefCell<Vec<LoadIssue>>>,
    used: Rc<RefCell<Vec<String>>>,
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights")
            .field("prefix", &self.prefix)
            .field("issues", &self.issues.borrow().len())
            .finish()
    }
}

impl Weights {
    /// A root view (empty prefix) of `source`.
    pub fn new(source: impl WeightSource + 'static) -> Self {
        Self {
            source: Rc::new(source),
            prefix: String::new(),
            issues: Rc::new(RefCell::new(Vec::new())),
            used: Rc::new(RefCell::new(Vec::new())),
        }
    }

    /// A view whose names are prefixed by `name.` (nested prefixes join with `.`).
    pub fn pp(&self, name: impl AsRef<str>) -> Self {
        let name = name.as_ref();
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        Self {
            source: Rc::clone(&self.source),
            prefix,
            issues: Rc::clone(&self.issues),
            used: Rc::clone(&self.used),
        }
    }

    /// The current prefix (empty at the root).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The full name of `name` under this prefix.
    pub fn full_name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// Whether the source holds `name` (under this prefix), e.g. for optional biases.
    pub fn contains(&self, name: &str) -> bool {
        self.source.fetch(&self.full_name(name)).is_some()
    }

    /// Fetches `name` with `shape` as row-major values; on a problem, records it and
    /// returns zeros (see module docs).
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Vec<f32> {
        let full = self.full_name(name);
        let numel: usize = shape.iter().product();
        self.used.borrow_mut().push(full.clone());
        let issue = match self.source.fetch(&full) {
            None => LoadIssue::Missing {
                name: full,
                expected: shape.to_vec(),
            },
            Some(Fetched::OtherDtype { dtype, .. }) => LoadIssue::WrongDtype {
                name: full,
                found: dtype,
            },
            Some(Fetched::F32 { shape: found, data }) => {
                if found != shape {
                    LoadIssue::WrongShape {
                        name: full,
                        expected: shape.to_vec(),
                        found,
                    }
                } else {
                    let bad = data.iter().filter(|v| !v.is_finite()).count();
                    if bad == 0 && data.len() == numel {
                        return data;
                    }
                    LoadIssue::NonFinite {
                        name: full,
                        count: bad,
                    }
                }
            }
        };
        self.issues.borrow_mut().push(issue);
        vec![0.0; numel]
    }

    /// Fetches a vector `[len]`.
    pub fn vector(&self, name: &str, len: usize) -> Vec<f32> {
        self.tensor(name, &[len])
    }

    /// Fetches a matrix `[rows, cols]`.
    pub fn matrix(&self, name: &str, rows: usize, cols: usize) -> Matrix {
        let data = self.tensor(name, &[rows, cols]);
        Matrix::from_vec(rows, cols, data).unwrap_or_else(|_| Matrix::zeros(rows, cols))
    }

    /// Fetches `[count, rows, cols]` as `count` matrices (e.g. per-head fast weights).
    pub fn stack(&self, name: &str, count: usize, rows: usize, cols: usize) -> Vec<Matrix> {
        let data = self.tensor(name, &[count, rows, cols]);
        data.chunks_exact((rows * cols).max(1))
            .take(count)
            .map(|c| {
                Matrix::from_vec(rows, cols, c.to_vec())
                    .unwrap_or_else(|_| Matrix::zeros(rows, cols))
            })
            .collect()
    }

    /// The problems recorded so far (all views of one source share them).
    pub fn issues(&self) -> Vec<LoadIssue> {
        self.issues.borrow().clone()
    }

    /// Names in the source that no `get` asked for (e.g. to warn about leftovers).
    pub fn unused(&self) -> Vec<String> {
        let used = self.used.borrow();
        self.source
            .names()
            .into_iter()
            .filter(|n| !used.contains(n))
            .collect()
    }

    /// `Err(Error::Weights)` listing every recorded problem, or `Ok(())`.
    pub fn finish(&self) -> Result<()> {
        let issues = self.issues.borrow();
        if issues.is_empty() {
            Ok(())
        } else {
            Err(Error::Weights(LoadIssues(issues.clone())))
        }
    }

    /// Runs `f` (a model constructor) and then [`Weights::finish`]: the recorded problems
    /// win over `f`'s own result, so placeholders never escape.
    pub fn build<M>(&self, f: impl FnOnce(&Weights) -> Result<M>) -> Result<M> {
        let built = f(self);
        self.finish()?;
        built
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::borrow::Cow;

    struct Raw {
        dtype: Dtype,
        shape: Vec<usize>,
        bytes: Vec<u8>,
    }
    impl safetensors::View for &Raw {
        fn dtype(&self) -> Dtype {
            self.dtype
        }
        fn shape(&self) -> &[usize] {
            &self.shape
        }
        fn data(&self) -> Cow<'_, [u8]> {
            Cow::Borrowed(&self.bytes)
        }
        fn data_len(&self) -> usize {
            self.bytes.len()
        }
    }
    fn f32_raw(shape: &[usize], v: &[f32]) -> Raw {
        Raw {
            dtype: Dtype::F32,
            shape: shape.to_vec(),
            bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    #[test]
    fn map_source_collects_all_problems() {
        let mut m = MapSource::new();
        m.insert("a.w", &[2, 3], vec![1.0; 6]).unwrap();
        m.insert("a.b", &[4], vec![0.0; 4]).unwrap();
        m.insert("a.nan", &[2], vec![1.0, f32::NAN]).unwrap();
        let w = Weights::new(m);
        let a = w.pp("a");
        assert_eq!(a.matrix("w", 2, 3).data(), &[1.0; 6]);
        assert_eq!(a.vector("b", 3), vec![0.0; 3]); // wrong shape → zeros + issue
        let _ = a.vector("missing", 2);
        let _ = a.vector("nan", 2);
        let err = w.finish().unwrap_err();
        let Error::Weights(LoadIssues(issues)) = &err else {
            panic!("{err}")
        };
        assert_eq!(issues.len(), 3);
        assert!(
            matches!(&issues[0], LoadIssue::WrongShape { name, found, .. } if name == "a.b" && found == &vec![4])
        );
        assert!(matches!(&issues[1], LoadIssue::Missing { name, .. } if name == "a.missing"));
        assert!(matches!(&issues[2], LoadIssue::NonFinite { name, count: 1 } if name == "a.nan"));
        let text = err.to_string();
        assert!(
            text.contains("a.b") && text.contains("a.missing") && text.contains("a.nan"),
            "{text}"
        );
    }

    #[test]
    fn check_specs_reads_shapes_only() {
        let mut m = MapSource::new();
        m.insert("a", &[2, 3], vec![0.0; 6]).unwrap();
        m.insert("b", &[4], vec![f32::NAN; 4]).unwrap();
        let specs = vec![
            ("a".to_string(), vec![2, 3]),
            ("b".to_string(), vec![4]),
            ("c".to_string(), vec![1 << 40, 1 << 20]),
            ("a".to_string(), vec![3, 2]),
        ];
        // A huge missing shape is only named, never allocated.
        let issues = check_specs(&m, &specs, false);
        assert!(
            matches!(&issues[..], [LoadIssue::Missing { name: c, .. }, LoadIssue::WrongShape { name: a, .. }] if c == "c" && a == "a"),
            "{issues:?}"
        );
        let issues = check_specs(&m, &specs, true);
        assert!(
            matches!(&issues[0], LoadIssue::NonFinite { name, count: 4 } if name == "b"),
            "{issues:?}"
        );
    }

    #[test]
    fn build_reports_issues_even_when_constructor_succeeds() {
        let w = Weights::new(MapSource::new());
        let r = w.build(|w| Ok(w.vector("x", 2)));
        assert!(matches!(r, Err(Error::Weights(_))));
    }

    #[test]
    fn safetensors_file_round_trip_and_dtype_check() {
        let dir = std::env::temp_dir().join(format!("ttt-core-w-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("w.safetensors");
        let a = f32_raw(&[2, 2], &[1.0, 2.0, 3.0, 4.0]);
        let b = Raw {
            dtype: Dtype::BF16,
            shape: vec![2],
            bytes: vec![0; 4],
        };
        let mut meta = HashMap::new();
        meta.insert("robottt.format_version".to_string(), "1".to_string());
        let bytes = safetensors::serialize([("m.a", &a), ("m.b", &b)], Some(meta)).unwrap();
        std::fs::write(&path, bytes).unwrap();

        let file = SafetensorsFile::open(&path).unwrap();
        assert_eq!(
            file.metadata()
                .get("robottt.format_version")
                .map(String::as_str),
            Some("1")
        );
        let w = Weights::new(file);
        let m = w.pp("m");
        assert_eq!(m.matrix("a", 2, 2).data(), &[1.0, 2.0, 3.0, 4.0]);
        let _ = m.vector("b", 2);
        assert_eq!(w.unused(), Vec::<String>::new());
        let issues = w.issues();
        assert!(
            matches!(&issues[..], [LoadIssue::WrongDtype { name, found }] if name == "m.b" && found == "BF16")
        );

        std::fs::write(&path, b"not a safetensors file").unwrap();
        assert!(matches!(
            SafetensorsFile::open(&path),
            Err(Error::Format { .. })
        ));
        assert!(matches!(
            SafetensorsFile::open(dir.join("nope")),
            Err(Error::Io { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
