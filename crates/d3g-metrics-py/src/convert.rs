//! Python objects to interchange records: a serde `Deserializer` over the objects that
//! `json.dumps` accepts, which reads them as `serde_json` reads the JSON text that
//! `json.dumps` writes. The record types and their parser messages are therefore those of
//! the JSONL reader (`invalid length 3, expected an array of length 4`,
//! ``missing field `gt` ``, ...), without the line and column (there is no text).
//!
//! Two things JSON text cannot carry are taken as well:
//! * non-finite floats (`float("nan")`, `np.nan`), which the record checks then name
//!   (``field `pred.scores[0]`: is NaN``);
//! * any object with a `tolist()` method (numpy arrays and scalars, of any dtype), read as
//!   the list or number it returns. Inside such a value, where the record holds an integer
//!   (labels, GT graph entries), a whole-number float or a boolean is that integer, so
//!   `np.zeros((n, n))` and boolean adjacency matrices are valid GT graphs.
//!
//! Fields that the record does not have are skipped without being read.

use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use serde::de::{self, DeserializeOwned, DeserializeSeed, IntoDeserializer, SeqAccess, Visitor};

type Error = serde_json::Error;

/// Reads `obj` as a `T`, with `serde_json`'s messages.
pub(crate) fn from_py<T: DeserializeOwned>(obj: &Bound<'_, PyAny>) -> Result<T, Error> {
    T::deserialize(Value {
        obj: obj.clone(),
        numpy: false,
    })
}

/// One Python object; `numpy` once it comes out of a `tolist()`.
struct Value<'py> {
    obj: Bound<'py, PyAny>,
    numpy: bool,
}

/// What an object is, in JSON terms.
enum Kind<'py> {
    Null,
    Bool(bool),
    Int(Bound<'py, PyAny>),
    Float(f64),
    Str(Bound<'py, PyString>),
    Seq(Items<'py>),
    Map(Bound<'py, PyDict>),
}

fn py_error(err: PyErr) -> Error {
    de::Error::custom(err)
}

impl<'py> Value<'py> {
    fn kind(self) -> Result<(Kind<'py>, bool), Error> {
        let Value { obj, numpy } = self;
        if let Some(kind) = builtin_kind(&obj, true) {
            return Ok((kind, numpy));
        }
        if obj.hasattr("tolist").map_err(py_error)? {
            let plain = obj.call_method0("tolist").map_err(py_error)?;
            return match builtin_kind(&plain, false) {
                Some(kind) => Ok((kind, true)),
                None => Err(not_serializable(&plain)),
            };
        }
        builtin_kind(&obj, false)
            .map(|kind| (kind, numpy))
            .ok_or_else(|| not_serializable(&obj))
    }

    /// Deserialization into an integer: as JSON, except that in a numpy value a
    /// whole-number float or a boolean is the integer it equals.
    fn integer<'de, V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        let (kind, numpy) = self.kind()?;
        if numpy {
            match kind {
                Kind::Bool(b) => return visitor.visit_u64(u64::from(b)),
                Kind::Float(f) if f.fract() == 0.0 && (0.0..TWO_64).contains(&f) => {
                    return visitor.visit_u64(f as u64)
                }
                Kind::Float(f) if f.fract() == 0.0 && (-TWO_63..0.0).contains(&f) => {
                    return visitor.visit_i64(f as i64)
                }
                _ => {}
            }
        }
        visit(kind, numpy, visitor)
    }
}

const TWO_63: f64 = 9_223_372_036_854_775_808.0;
const TWO_64: f64 = 18_446_744_073_709_551_616.0;

/// The JSON kind of a built-in object (`exact`: of that very type, not a subclass).
fn builtin_kind<'py>(obj: &Bound<'py, PyAny>, exact: bool) -> Option<Kind<'py>> {
    fn is<'py, T: pyo3::PyTypeInfo>(obj: &Bound<'py, PyAny>, exact: bool) -> bool {
        if exact {
            obj.is_exact_instance_of::<T>()
        } else {
            obj.is_instance_of::<T>()
        }
    }
    Some(if obj.is_none() {
        Kind::Null
    } else if let Ok(b) = obj.cast::<PyBool>() {
        Kind::Bool(b.is_true())
    } else if is::<PyInt>(obj, exact) {
        Kind::Int(obj.clone())
    } else if is::<PyFloat>(obj, exact) {
        Kind::Float(obj.cast::<PyFloat>().ok()?.value())
    } else if is::<PyString>(obj, exact) {
        Kind::Str(obj.cast::<PyString>().ok()?.clone())
    } else if is::<PyList>(obj, exact) {
        Kind::Seq(Items::List(obj.cast::<PyList>().ok()?.clone()))
    } else if is::<PyTuple>(obj, exact) {
        Kind::Seq(Items::Tuple(obj.cast::<PyTuple>().ok()?.clone()))
    } else if is::<PyDict>(obj, exact) {
        Kind::Map(obj.cast::<PyDict>().ok()?.clone())
    } else {
        return None;
    })
}

/// `json.dumps`'s message for an object it cannot write.
fn not_serializable(obj: &Bound<'_, PyAny>) -> Error {
    let name = obj
        .get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "?".to_string());
    de::Error::custom(format!("Object of type {name} is not JSON serializable"))
}

/// Hands `kind` to `visitor` as `serde_json` hands it the same JSON value.
fn visit<'de, V: Visitor<'de>>(kind: Kind<'_>, numpy: bool, visitor: V) -> Result<V::Value, Error> {
    match kind {
        Kind::Null => visitor.visit_unit(),
        Kind::Bool(b) => visitor.visit_bool(b),
        // serde_json: a non-negative integer is a u64, a negative one an i64, and one out
        // of both ranges an f64.
        Kind::Int(i) => {
            if let Ok(v) = i.extract::<u64>() {
                visitor.visit_u64(v)
            } else if let Ok(v) = i.extract::<i64>() {
                visitor.visit_i64(v)
            } else {
                match i.extract::<f64>() {
                    Ok(v) => visitor.visit_f64(v),
                    Err(_) => Err(de::Error::custom("number out of range")),
                }
            }
        }
        Kind::Float(f) => visitor.visit_f64(f),
        Kind::Str(s) => visitor.visit_str(&s.to_cow().map_err(py_error)?),
        Kind::Seq(items) => {
            let mut seq = Seq {
                len: items.len(),
                items,
                index: 0,
                numpy,
            };
            let value = visitor.visit_seq(&mut seq)?;
            if seq.index < seq.len {
                // What serde_json says of `[0, 0, 1, 1, 5]` read as a box.
                return Err(de::Error::custom("trailing characters"));
            }
            Ok(value)
        }
        Kind::Map(dict) => {
            let entries: Vec<_> = dict.iter().collect();
            visitor.visit_map(Map {
                entries: entries.into_iter(),
                value: None,
                numpy,
            })
        }
    }
}

impl<'de> de::Deserializer<'de> for Value<'_> {
    type Error = Error;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        let (kind, numpy) = self.kind()?;
        visit(kind, numpy, visitor)
    }

    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        if self.obj.is_none() {
            visitor.visit_none()
        } else {
            visitor.visit_some(self)
        }
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value, Error> {
        visitor.visit_newtype_struct(self)
    }

    /// A field the record does not have: not read at all.
    fn deserialize_ignored_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        visitor.visit_unit()
    }

    fn deserialize_u8<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }
    fn deserialize_u16<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }
    fn deserialize_u32<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }
    fn deserialize_u64<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }
    fn deserialize_i8<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }
    fn deserialize_i16<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }
    fn deserialize_i32<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }
    fn deserialize_i64<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
        self.integer(visitor)
    }

    serde::forward_to_deserialize_any! {
        bool i128 u128 f32 f64 char str string bytes byte_buf unit unit_struct seq tuple
        tuple_struct map struct enum identifier
    }
}

/// The elements of a list or tuple.
enum Items<'py> {
    List(Bound<'py, PyList>),
    Tuple(Bound<'py, PyTuple>),
}

impl<'py> Items<'py> {
    fn len(&self) -> usize {
        match self {
            Items::List(l) => l.len(),
            Items::Tuple(t) => t.len(),
        }
    }

    fn get(&self, i: usize) -> PyResult<Bound<'py, PyAny>> {
        match self {
            Items::List(l) => l.get_item(i),
            Items::Tuple(t) => t.get_item(i),
        }
    }
}

struct Seq<'py> {
    items: Items<'py>,
    len: usize,
    index: usize,
    numpy: bool,
}

impl<'de> SeqAccess<'de> for &mut Seq<'_> {
    type Error = Error;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, Error> {
        if self.index >= self.len {
            return Ok(None);
        }
        let obj = self.items.get(self.index).map_err(py_error)?;
        self.index += 1;
        seed.deserialize(Value {
            obj,
            numpy: self.numpy,
        })
        .map(Some)
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.len - self.index)
    }
}

struct Map<'py> {
    entries: std::vec::IntoIter<(Bound<'py, PyAny>, Bound<'py, PyAny>)>,
    value: Option<Bound<'py, PyAny>>,
    numpy: bool,
}

impl<'de> de::MapAccess<'de> for Map<'_> {
    type Error = Error;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, Error> {
        let Some((key, value)) = self.entries.next() else {
            return Ok(None);
        };
        let key = key
            .cast::<PyString>()
            .map_err(|_| <Error as de::Error>::custom("key must be a string"))?
            .to_cow()
            .map_err(py_error)?
            .into_owned();
        self.value = Some(value);
        seed.deserialize(key.into_deserializer()).map(Some)
    }

    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, Error> {
        let obj = self
            .value
            .take()
            .ok_or_else(|| <Error as de::Error>::custom("value without key"))?;
        seed.deserialize(Value {
            obj,
            numpy: self.numpy,
        })
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.entries.len())
    }
}
