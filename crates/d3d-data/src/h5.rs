//! HDF5 helpers shared by the D4RL and Minari readers (layouts in
//! ../shared/design/reference-facts.md, "Datasets"): opening a file with one-line errors, typed
//! reads of [N] / [N, dim] arrays and flags, `infos/*` arrays and scalar metadata.
//!
//! Every read checks the dtype class and rank before reading, and converts through HDF5's own
//! conversions (f64 → f32, bool enum / u8 / f32 → flag), so nothing from a file is trusted to
//! be a valid Rust value.

use std::collections::BTreeMap;
use std::path::Path;

use d3d_core::{Array, ArrayData, MetaValue};
use hdf5::types::{FixedAscii, FixedUnicode, TypeDescriptor, VarLenAscii, VarLenUnicode};
use hdf5::LocationType;

use crate::{DataError, DataErrorKind};

/// HDF5's error stacks can span lines; errors here are one line.
pub(crate) fn condense(e: &hdf5::Error) -> String {
    let text = e.to_string();
    let mut one: String = text.split_whitespace().collect::<Vec<_>>().join(" ");
    if one.len() > 400 {
        let cut = (0..=400)
            .rev()
            .find(|&i| one.is_char_boundary(i))
            .unwrap_or(0);
        one.truncate(cut);
        one.push('…');
    }
    one
}

/// Rows of a [N] or [N, cols] array, row-major.
pub(crate) struct Rows<T> {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<T>,
}

/// The file being read, for error messages.
pub(crate) struct Ctx<'a> {
    pub path: &'a Path,
    /// Bytes of the file: a bound on what a sane dataset can claim to hold.
    file_len: u64,
}

impl<'a> Ctx<'a> {
    pub fn new(path: &'a Path) -> Self {
        let file_len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        Self { path, file_len }
    }

    pub fn err(&self, kind: DataErrorKind) -> DataError {
        DataError::new(self.path, kind)
    }

    pub fn h5_error(&self, key: &str, e: &hdf5::Error) -> DataError {
        self.err(DataErrorKind::Hdf5 {
            key: key.to_string(),
            message: condense(e),
        })
    }

    /// Opens the file read-only; a missing path, a directory and a non-HDF5 / truncated /
    /// corrupt file each give their own error.
    pub fn open(&self) -> Result<hdf5::File, DataError> {
        match self.path.try_exists() {
            Ok(true) => {}
            Ok(false) => return Err(self.err(DataErrorKind::NotFound)),
            Err(e) => return Err(self.err(DataErrorKind::Io(e.to_string()))),
        }
        if self.path.is_dir() {
            return Err(self.err(DataErrorKind::Invalid(
                "is a directory, expected an HDF5 file".into(),
            )));
        }
        // HDF5 reads by seeking: a FIFO would block the open until a writer came, a device
        // would be read as garbage
        if !self.path.is_file() {
            return Err(self.err(DataErrorKind::Invalid(
                "is not a regular file (a FIFO, socket or device), expected an HDF5 file".into(),
            )));
        }
        hdf5::File::open(self.path).map_err(|e| self.err(DataErrorKind::NotHdf5(condense(&e))))
    }

    /// What `name` (one path segment) is in `group`, `None` when absent.
    pub fn member_type(
        &self,
        group: &hdf5::Group,
        key: &str,
        name: &str,
    ) -> Result<Option<LocationType>, DataError> {
        if !group.link_exists(name) {
            return Ok(None);
        }
        group
            .loc_type_by_name(name)
            .map(Some)
            .map_err(|e| self.h5_error(key, &e))
    }

    /// The dataset `name` of `group`; `key` is its full path for errors. Missing → MissingKey;
    /// a group where a dataset should be → Unsupported with `what_group` as the explanation.
    pub fn dataset(
        &self,
        group: &hdf5::Group,
        key: &str,
        name: &str,
    ) -> Result<hdf5::Dataset, DataError> {
        self.optional_dataset(group, key, name)?
            .ok_or_else(|| self.err(DataErrorKind::MissingKey(key.to_string())))
    }

    /// Like [`Ctx::dataset`] but `None` when absent.
    pub fn optional_dataset(
        &self,
        group: &hdf5::Group,
        key: &str,
        name: &str,
    ) -> Result<Option<hdf5::Dataset>, DataError> {
        match self.member_type(group, key, name)? {
            None => Ok(None),
            Some(LocationType::Dataset) => group
                .dataset(name)
                .map(Some)
                .map_err(|e| self.h5_error(key, &e)),
            Some(_) => Err(self.err(DataErrorKind::Unsupported(format!(
                "`{key}` is a group, expected a dataset"
            )))),
        }
    }

    /// The group `name` of `group`, `None` when absent or not a group.
    pub fn optional_group(
        &self,
        group: &hdf5::Group,
        key: &str,
        name: &str,
    ) -> Result<Option<hdf5::Group>, DataError> {
        match self.member_type(group, key, name)? {
            Some(LocationType::Group) => group
                .group(name)
                .map(Some)
                .map_err(|e| self.h5_error(key, &e)),
            _ => Ok(None),
        }
    }

    fn descriptor(&self, c: &hdf5::Container, key: &str) -> Result<TypeDescriptor, DataError> {
        c.dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| self.h5_error(key, &e))
    }

    fn shape(&self, c: &hdf5::Container, key: &str) -> Result<Vec<usize>, DataError> {
        c.get_shape().map_err(|e| self.h5_error(key, &e))
    }

    /// Refuses arrays that claim far more data than the file could hold (a corrupt header must
    /// not become a huge allocation).
    fn check_size(&self, key: &str, shape: &[usize], elem: usize) -> Result<(), DataError> {
        let bytes = shape
            .iter()
            .try_fold(elem as u64, |acc, &d| acc.checked_mul(d as u64));
        let limit = self.file_len.saturating_mul(1024).saturating_add(1 << 30);
        match bytes {
            Some(b) if b <= limit => Ok(()),
            _ => Err(self.err(DataErrorKind::Shape {
                key: key.to_string(),
                shape: shape.to_vec(),
                expected: format!(
                    "a size this {} byte file can hold (corrupt?)",
                    self.file_len
                ),
            })),
        }
    }

    /// A numeric [N] or [N, cols] dataset as f32 ([N] gives cols = 1).
    pub fn read_f32_rows(&self, ds: &hdf5::Dataset, key: &str) -> Result<Rows<f32>, DataError> {
        let desc = self.descriptor(ds, key)?;
        if !is_numeric(&desc) {
            return Err(self.err(DataErrorKind::Dtype {
                key: key.to_string(),
                found: desc.to_string(),
                expected: "a float or integer type".into(),
            }));
        }
        let shape = self.shape(ds, key)?;
        let (rows, cols) = match shape[..] {
            [n] => (n, 1),
            [n, d] => (n, d),
            _ => {
                return Err(self.err(DataErrorKind::Shape {
                    key: key.to_string(),
                    shape,
                    expected: "[N] or [N, dim]".into(),
                }))
            }
        };
        self.check_size(key, &shape, 4)?;
        let data = ds.read_raw::<f32>().map_err(|e| self.h5_error(key, &e))?;
        Ok(Rows { rows, cols, data })
    }

    /// A [N] (or [N, 1]) dataset of flags: bool (h5py's enum), integers or floats, non-zero is
    /// true.
    pub fn read_flags(&self, ds: &hdf5::Dataset, key: &str) -> Result<Vec<bool>, DataError> {
        let desc = self.descriptor(ds, key)?;
        if !(is_numeric(&desc) || desc == TypeDescriptor::Boolean) {
            return Err(self.err(DataErrorKind::Dtype {
                key: key.to_string(),
                found: desc.to_string(),
                expected: "bool, an integer or a float type".into(),
            }));
        }
        let shape = self.shape(ds, key)?;
        if !matches!(shape[..], [_] | [_, 1]) {
            return Err(self.err(DataErrorKind::Shape {
                key: key.to_string(),
                shape,
                expected: "[N] or [N, 1]".into(),
            }));
        }
        self.check_size(key, &shape, 8)?;
        let raw = ds.read_raw::<f64>().map_err(|e| self.h5_error(key, &e))?;
        if let Some(row) = raw.iter().position(|v| v.is_nan()) {
            return Err(self.err(DataErrorKind::NonFinite {
                key: key.to_string(),
                row,
                value: f64::NAN,
            }));
        }
        Ok(raw.into_iter().map(|v| v != 0.0).collect())
    }

    /// A numeric dataset of rank ≥ 1 as an [`Array`] (f32, f64, i64 or bool); `None` for other
    /// dtypes (strings, compounds) and scalars.
    pub fn read_array(&self, ds: &hdf5::Dataset, key: &str) -> Result<Option<Array>, DataError> {
        let desc = self.descriptor(ds, key)?;
        let shape = self.shape(ds, key)?;
        if shape.is_empty() {
            return Ok(None);
        }
        let read_err = |e: hdf5::Error| self.h5_error(key, &e);
        let data = match desc {
            TypeDescriptor::Float(hdf5::types::FloatSize::U4) => {
                self.check_size(key, &shape, 4)?;
                ArrayData::F32(ds.read_raw::<f32>().map_err(read_err)?)
            }
            TypeDescriptor::Float(_) => {
                self.check_size(key, &shape, 8)?;
                ArrayData::F64(ds.read_raw::<f64>().map_err(read_err)?)
            }
            TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
                self.check_size(key, &shape, 8)?;
                ArrayData::I64(ds.read_raw::<i64>().map_err(read_err)?)
            }
            TypeDescriptor::Boolean => {
                self.check_size(key, &shape, 1)?;
                let raw = ds.read_raw::<u8>().map_err(read_err)?;
                ArrayData::Bool(raw.into_iter().map(|b| b != 0).collect())
            }
            _ => return Ok(None),
        };
        Array::new(shape, data)
            .map(Some)
            .map_err(|e| self.err(DataErrorKind::Invalid(format!("`{key}`: {e}"))))
    }

    /// Every numeric dataset below `group`, keyed by its path below it (`qpos`, `a/b`);
    /// `prefix` is the group's path for errors.
    pub fn read_arrays(
        &self,
        group: &hdf5::Group,
        prefix: &str,
    ) -> Result<BTreeMap<String, Array>, DataError> {
        let mut out = BTreeMap::new();
        self.walk(group, prefix, "", &mut |ctx, ds, key, rel| {
            if let Some(a) = ctx.read_array(ds, key)? {
                out.insert(rel.to_string(), a);
            }
            Ok(())
        })?;
        Ok(out)
    }

    /// Visits every dataset below `group` (sorted by name), recursing into subgroups.
    fn walk(
        &self,
        group: &hdf5::Group,
        prefix: &str,
        rel: &str,
        f: &mut Visitor<'_, 'a>,
    ) -> Result<(), DataError> {
        let mut names = group
            .member_names()
            .map_err(|e| self.h5_error(prefix, &e))?;
        names.sort();
        for name in names {
            let key = format!("{prefix}/{name}");
            let rel_key = if rel.is_empty() {
                name.clone()
            } else {
                format!("{rel}/{name}")
            };
            match self.member_type(group, &key, &name)? {
                Some(LocationType::Dataset) => {
                    let ds = group.dataset(&name).map_err(|e| self.h5_error(&key, &e))?;
                    f(self, &ds, &key, &rel_key)?;
                }
                Some(LocationType::Group) => {
                    let sub = group.group(&name).map_err(|e| self.h5_error(&key, &e))?;
                    self.walk(&sub, &key, &rel_key, f)?;
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// A scalar (or one-element) value of a dataset or attribute; `None` for arrays and for
    /// dtypes that are not bool, integer, float or string.
    pub fn read_meta(
        &self,
        c: &hdf5::Container,
        key: &str,
    ) -> Result<Option<MetaValue>, DataError> {
        let desc = self.descriptor(c, key)?;
        if c.size() != 1 {
            return Ok(None);
        }
        let read_err = |e: hdf5::Error| self.h5_error(key, &e);
        fn first<T>(v: Vec<T>) -> Option<T> {
            v.into_iter().next()
        }
        let value = match desc {
            TypeDescriptor::Boolean => {
                first(c.read_raw::<u8>().map_err(read_err)?).map(|b| MetaValue::Bool(b != 0))
            }
            TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
                first(c.read_raw::<i64>().map_err(read_err)?).map(MetaValue::Int)
            }
            TypeDescriptor::Float(_) => {
                first(c.read_raw::<f64>().map_err(read_err)?).map(MetaValue::Float)
            }
            TypeDescriptor::FixedAscii(_) => {
                first(c.read_raw::<FixedAscii<4096>>().map_err(read_err)?)
                    .map(|s| MetaValue::Str(s.as_str().to_string()))
            }
            TypeDescriptor::FixedUnicode(_) => {
                first(c.read_raw::<FixedUnicode<4096>>().map_err(read_err)?)
                    .map(|s| MetaValue::Str(s.as_str().to_string()))
            }
            TypeDescriptor::VarLenAscii => first(c.read_raw::<VarLenAscii>().map_err(read_err)?)
                .map(|s| MetaValue::Str(s.as_str().to_string())),
            TypeDescriptor::VarLenUnicode => {
                first(c.read_raw::<VarLenUnicode>().map_err(read_err)?)
                    .map(|s| MetaValue::Str(s.as_str().to_string()))
            }
            _ => None,
        };
        Ok(value)
    }

    /// The scalar attributes of `loc` (`key` names it in errors) into `out`.
    pub fn read_attrs(
        &self,
        loc: &hdf5::Location,
        key: &str,
        out: &mut BTreeMap<String, MetaValue>,
    ) -> Result<(), DataError> {
        let names = loc.attr_names().map_err(|e| self.h5_error(key, &e))?;
        for name in names {
            let akey = format!("{key}@{name}");
            let attr = loc.attr(&name).map_err(|e| self.h5_error(&akey, &e))?;
            if let Some(v) = self.read_meta(&attr, &akey)? {
                out.insert(name, v);
            }
        }
        Ok(())
    }

    /// The scalar datasets below `group`, keyed by their path below it, into `out`.
    pub fn read_meta_datasets(
        &self,
        group: &hdf5::Group,
        prefix: &str,
        out: &mut BTreeMap<String, MetaValue>,
    ) -> Result<(), DataError> {
        self.walk(group, prefix, "", &mut |ctx, ds, key, rel| {
            if let Some(v) = ctx.read_meta(ds, key)? {
                out.insert(rel.to_string(), v);
            }
            Ok(())
        })
    }
}

/// Called by [`Ctx::walk`] with each dataset, its full key and its key below the walked group.
type Visitor<'f, 'a> =
    dyn FnMut(&Ctx<'a>, &hdf5::Dataset, &str, &str) -> Result<(), DataError> + 'f;

fn is_numeric(desc: &TypeDescriptor) -> bool {
    matches!(
        desc,
        TypeDescriptor::Float(_) | TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_)
    )
}

/// The group at `segments` below `root`, created where missing.
pub(crate) fn ensure_group(root: &hdf5::Group, segments: &[&str]) -> hdf5::Result<hdf5::Group> {
    let mut g = root.clone();
    for s in segments {
        g = if g.link_exists(s) {
            g.group(s)?
        } else {
            g.create_group(s)?
        };
    }
    Ok(g)
}

/// Splits a key (`a/b/c`) into path segments; `None` when a segment is empty, `.` or `..`.
pub(crate) fn key_segments(key: &str) -> Option<Vec<&str>> {
    let segs: Vec<&str> = key.split('/').collect();
    let ok = segs
        .iter()
        .all(|s| !s.is_empty() && *s != "." && *s != ".." && !s.contains('\0'));
    ok.then_some(segs)
}
