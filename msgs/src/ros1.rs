//! ROS 1 messages into ROS 2's CDR: what a ROS 1 bag's messages become in a ROS 2 bag.
//!
//! A ROS 1 bag stores, per connection, the type's name (`pkg/Name`) and its full message
//! definition (the `.msg` text, then `MSG: pkg/Type` blocks for every type it uses: the
//! layout [`Schema::parse`] reads). [`Ros1Type::new`] parses that definition once;
//! [`Ros1Type::to_cdr`] then rewrites each message along it in one pass:
//! - ROS 1 serialisation is little-endian and packed; CDR aligns every primitive to its
//!   size (8-byte types to 8), relative to the byte after the encapsulation header, and
//!   numeric sequences align only when they have elements (as [`crate::cdr`] and every
//!   ROS 2 serialiser do);
//! - a ROS 1 string is a `u32` length and the bytes; a CDR string counts and ends with
//!   a NUL (the bytes are copied as they are: nothing is lost, even if they are not
//!   UTF-8);
//! - `std_msgs/Header` loses its `seq` (ROS 2's has none); `time` and `duration` become
//!   `builtin_interfaces/Time` and `Duration`, the same 8 bytes;
//! - ROS 1 `byte` is `int8` and `char` is `uint8`, which is what ROS 2 calls them;
//! - a `bool` is any byte in ROS 1 (non-zero is true) and 0 or 1 in CDR: it becomes 0 or 1;
//! - a message without fields is one byte, as rosidl gives it one
//!   (`structure_needs_at_least_one_member`);
//! - field names are written in lower case, as ROS 2 requires (its ports of ROS 1 types
//!   did the same: `CameraInfo.K` is `k`).
//!
//! The ROS 2 schema text ([`Ros1Type::ros2_text`]) is this crate's own definition where
//! it defines the type and its wire form is the converted one (so `sensor_msgs/msg/Imu`
//! decodes by its ROS 2 field names, `CameraInfo.k` rather than ROS 1's `K`). Where this
//! crate defines the type with other fields (ROS 2 added `texture`, `uv_coordinates` and
//! `mesh_file` to `visualization_msgs/Marker`), the message is migrated to that
//! definition: fields matched by (lower-case) name, those ROS 2 added given their default
//! (zero, empty, or the definition's own), those it removed dropped; this needs every
//! field of both to be of one kind (numbers, strings, messages alike in turn), else the
//! type keeps its ROS 1 layout. Any other type is the ROS 1 definition rewritten in ROS 2
//! terms.
//!
//! Every length is checked against the bytes left before anything is allocated, and an
//! error names the field path and the byte offset in the ROS 1 message.

use crate::dynamic::{ArrayKind, BaseType, FieldType, MessageType, Primitive, Schema, SchemaError, Value};
use std::fmt;

/// A ROS 1 message that could not be read along its definition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ros1DecodeError {
    /// `Type.field[3].inner` from the root inwards.
    pub path: String,
    /// Byte offset in the ROS 1 message.
    pub offset: usize,
    pub what: String,
}

impl fmt::Display for Ros1DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ROS 1 message: {} at byte {}: {}", self.path, self.offset, self.what)
    }
}

impl std::error::Error for Ros1DecodeError {}

/// A ROS 1 message type, ready to rewrite its messages as CDR.
#[derive(Debug, Clone)]
pub struct Ros1Type {
    schema: Schema,
    /// Per type of the schema: the fewest bytes one ROS 1 message of it takes.
    min_size: Vec<usize>,
    /// The index of `std_msgs/Header` in the schema, when it has ROS 1's `seq`.
    header: Option<usize>,
    ros2_name: String,
    ros2_text: String,
    /// This crate's ROS 2 definition, when messages are migrated to it; and the ROS 1
    /// layout in CDR terms, which they are decoded by first.
    migrate: Option<(Schema, Schema)>,
}

/// A ROS 1 type name (`pkg/Name`) in ROS 2 spelling (`pkg/msg/Name`); anything else as it is.
pub fn ros2_type_name(ros1: &str) -> String {
    match ros1.split_once('/') {
        Some((p, n)) if !n.contains('/') => format!("{p}/msg/{n}"),
        _ => ros1.to_string(),
    }
}

impl Ros1Type {
    /// Parses a ROS 1 connection's type (`pkg/Name`) and `message_definition`.
    ///
    /// # Errors
    /// A [`SchemaError`] naming the type and line when the definition cannot be read or
    /// uses what ROS 1 does not have (`wstring`, bounded arrays).
    pub fn new(type_name: &str, definition: &str) -> Result<Self, SchemaError> {
        let schema = Schema::parse(type_name, definition)?;
        let bad = |t: &MessageType, line: usize, what: &str| SchemaError {
            type_name: t.name.clone(),
            line,
            message: format!("{what} (not a ROS 1 definition)"),
        };
        for t in schema.types() {
            for f in &t.fields {
                if f.ty.base == BaseType::Primitive(Primitive::WString) {
                    return Err(bad(t, f.line, "wstring"));
                }
                if matches!(f.ty.array, ArrayKind::Bounded(_)) || f.ty.string_bound.is_some() {
                    return Err(bad(t, f.line, "a bounded array or string"));
                }
            }
        }
        let header = schema.types().iter().position(|t| {
            t.name == "std_msgs/Header"
                && t.fields.first().is_some_and(|f| {
                    f.name == "seq"
                        && f.ty.base == BaseType::Primitive(Primitive::Uint32)
                        && f.ty.array == ArrayKind::Single
                })
        });
        let mut memo = vec![None; schema.types().len()];
        let min_size = (0..memo.len()).map(|i| ros1_min_size(schema.types(), &mut memo, i)).collect();
        let ros2_name = ros2_type_name(&schema.root().name);
        let mut me = Self { schema, min_size, header, ros2_name, ros2_text: String::new(), migrate: None };
        me.ros2_text = match me.registry_definition() {
            Some((text, None)) => text,
            Some((text, Some(target))) => {
                me.migrate = Some((target, Schema::parse(&me.ros2_name, &me.converted_text())?));
                text
            }
            None => me.converted_text(),
        };
        Ok(me)
    }

    /// `pkg/msg/Name`, the ROS 2 type name.
    pub fn ros2_name(&self) -> &str {
        &self.ros2_name
    }

    /// The ROS 2 schema text (`ros2msg`, as MCAP and rosbag2 store it).
    pub fn ros2_text(&self) -> &str {
        &self.ros2_text
    }

    /// Rewrites one ROS 1 serialised message as CDR with its encapsulation header.
    ///
    /// # Errors
    /// [`Ros1DecodeError`] when the message is shorter than its definition needs, a count
    /// runs past its end, or bytes are left over.
    pub fn to_cdr(&self, ros1: &[u8]) -> Result<Vec<u8>, Ros1DecodeError> {
        let mut w = crate::cdr::CdrWriter::with_header(ros1.len() + ros1.len() / 4 + 16);
        let mut t = Transcode { input: ros1, pos: 0, out: &mut w, ty: self, path: Vec::new() };
        t.message(self.schema.root_index())?;
        if t.pos != ros1.len() {
            return Err(t.error(format!("{} bytes left over after the message", ros1.len() - t.pos)));
        }
        let cdr = w.into_inner();
        let Some((target, own)) = &self.migrate else { return Ok(cdr) };
        let value = own.decode(&cdr).map_err(|e| Ros1DecodeError {
            path: self.schema.root().short_name().to_string(),
            offset: 0,
            what: format!("migrating to the ROS 2 definition: {e}"),
        })?;
        let mut out = crate::cdr::CdrWriter::with_header(cdr.len() + 64);
        encode_message(target, target.root_index(), Some(&value), &mut out);
        Ok(out.into_inner())
    }

    /// This crate's ROS 2 definition of the type, when it has one that its messages are
    /// written by: its text, and its schema when they must be migrated to it (`None`:
    /// the converted wire form is already its own).
    fn registry_definition(&self) -> Option<(String, Option<Schema>)> {
        let text = crate::registry::by_name(&self.ros2_name)?.descriptor.schema_text();
        let ros2 = Schema::parse(&self.ros2_name, &text).ok()?;
        let (a, b) = (self.schema.root_index(), ros2.root_index());
        if self.same_wire(a, &ros2, b) {
            Some((text, None))
        } else {
            self.same_kinds(a, &ros2, b, 0).then_some((text, Some(ros2)))
        }
    }

    /// Whether type `a` of this schema migrates to type `b` of `other`: every field of
    /// `b` that `a` also has (by lower-case name) is of the same kind, recursively.
    fn same_kinds(&self, a: usize, other: &Schema, b: usize, depth: usize) -> bool {
        if depth > crate::dynamic::MAX_NESTING {
            return false;
        }
        let ta = &self.schema.types()[a];
        other.types()[b].fields.iter().all(|fb| {
            let Some(fa) = ta.fields.iter().find(|f| f.name.to_ascii_lowercase() == fb.name) else { return true };
            let seq = |k: ArrayKind| !matches!(k, ArrayKind::Single);
            seq(fa.ty.array) == seq(fb.ty.array)
                && match (fa.ty.base, fb.ty.base) {
                    (BaseType::Primitive(p), BaseType::Primitive(q)) => {
                        (p == Primitive::String) == (q == Primitive::String)
                            && (p == Primitive::Bool) == (q == Primitive::Bool)
                    }
                    (BaseType::Message(i), BaseType::Message(j)) => self.same_kinds(i, other, j, depth + 1),
                    _ => false,
                }
        })
    }

    /// Whether type `a` of this schema, converted, is laid out on the wire as type `b`
    /// of `other` (names aside; one-byte integers are one kind).
    fn same_wire(&self, a: usize, other: &Schema, b: usize) -> bool {
        let fa: Vec<_> = self.schema.types()[a]
            .fields
            .iter()
            .enumerate()
            .filter(|(k, _)| !(Some(a) == self.header && *k == 0))
            .map(|(_, f)| f.ty)
            .collect();
        let fb: Vec<FieldType> = other.types()[b].fields.iter().map(|f| f.ty).collect();
        fa.len() == fb.len()
            && fa.iter().zip(&fb).all(|(x, y)| {
                x.array == y.array
                    && x.string_bound == y.string_bound
                    && match (x.base, y.base) {
                        (BaseType::Primitive(p), BaseType::Primitive(q)) => wire_kind(p) == wire_kind(q),
                        (BaseType::Message(i), BaseType::Message(j)) => self.same_wire(i, other, j),
                        _ => false,
                    }
            })
    }

    /// The ROS 1 definition in ROS 2 terms: the root's text, then each type it uses after
    /// a separator and `MSG: pkg/Name`.
    fn converted_text(&self) -> String {
        let types = self.schema.types();
        let root = self.schema.root_index();
        let mut order = vec![root];
        order.extend((0..types.len()).filter(|&i| i != root));
        let mut out = String::new();
        for (k, &i) in order.iter().enumerate() {
            let t = &types[i];
            if k > 0 {
                out.push_str(&"=".repeat(80));
                out.push_str(&format!("\nMSG: {}\n", t.name));
            }
            for c in &t.constants {
                out.push_str(&format!("{} {}={}\n", ros2_primitive(c.ty), c.name, constant_text(&c.value)));
            }
            for (j, f) in t.fields.iter().enumerate() {
                if Some(i) == self.header && j == 0 {
                    continue;
                }
                let base = match f.ty.base {
                    BaseType::Primitive(p) => ros2_primitive(p).to_string(),
                    BaseType::Message(m) => types[m].name.clone(),
                };
                let array = match f.ty.array {
                    ArrayKind::Single => String::new(),
                    ArrayKind::Fixed(n) => format!("[{n}]"),
                    ArrayKind::Unbounded => "[]".into(),
                    ArrayKind::Bounded(n) => format!("[<={n}]"),
                };
                // ROS 2 field names are lower case (its ports of ROS 1 types renamed
                // `K` to `k`); a name that would then clash keeps its case.
                let lower = f.name.to_ascii_lowercase();
                let clash = lower != f.name && t.fields.iter().any(|g| g.name == lower);
                let name = if clash { &f.name } else { &lower };
                out.push_str(&format!("{base}{array} {name}\n"));
            }
        }
        out
    }
}

/// The fewest bytes one ROS 1 message of type `i` takes (the schema is acyclic).
fn ros1_min_size(types: &[MessageType], memo: &mut [Option<usize>], i: usize) -> usize {
    if let Some(s) = memo[i] {
        return s;
    }
    let mut total = 0usize;
    for f in &types[i].fields {
        let one = match f.ty.base {
            BaseType::Primitive(p) => ros1_size(p),
            BaseType::Message(j) => ros1_min_size(types, memo, j),
        };
        total = total.saturating_add(match f.ty.array {
            ArrayKind::Single => one,
            ArrayKind::Fixed(k) => one.saturating_mul(k),
            ArrayKind::Unbounded | ArrayKind::Bounded(_) => 4,
        });
    }
    memo[i] = Some(total);
    total
}

/// The bytes of one ROS 1 value (a string's length prefix for a string).
fn ros1_size(p: Primitive) -> usize {
    match p {
        Primitive::Bool | Primitive::Byte | Primitive::Char | Primitive::Int8 | Primitive::Uint8 => 1,
        Primitive::Int16 | Primitive::Uint16 => 2,
        Primitive::Int32 | Primitive::Uint32 | Primitive::Float32 | Primitive::String | Primitive::WString => 4,
        Primitive::Int64 | Primitive::Uint64 | Primitive::Float64 => 8,
    }
}

/// What a primitive is on the wire: one-byte integers are one kind.
fn wire_kind(p: Primitive) -> Primitive {
    match p {
        Primitive::Byte | Primitive::Char | Primitive::Int8 | Primitive::Uint8 => Primitive::Uint8,
        other => other,
    }
}

/// ROS 1's `byte` is signed and its `char` unsigned: ROS 2's `int8` and `uint8`.
fn ros2_primitive(p: Primitive) -> &'static str {
    match p {
        Primitive::Byte => "int8",
        Primitive::Char => "uint8",
        other => other.name(),
    }
}

fn constant_text(v: &Value) -> String {
    match v {
        Value::Bool(b) => b.to_string(),
        Value::I64(i) => i.to_string(),
        Value::U64(u) => u.to_string(),
        Value::F64(f) => format!("{f:?}"),
        Value::String(s) => format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\"")),
        other => format!("{other:?}"),
    }
}

struct Transcode<'a> {
    input: &'a [u8],
    pos: usize,
    out: &'a mut crate::cdr::CdrWriter,
    ty: &'a Ros1Type,
    /// Where the transcoder is, for errors (no allocation per field).
    path: Vec<Seg<'a>>,
}

#[derive(Clone, Copy)]
enum Seg<'a> {
    Field(&'a str),
    Index(usize),
}

impl<'a> Transcode<'a> {
    fn error(&self, what: impl Into<String>) -> Ros1DecodeError {
        let mut path = self.ty.schema.root().short_name().to_string();
        for p in &self.path {
            match p {
                Seg::Field(f) => {
                    path.push('.');
                    path.push_str(f);
                }
                Seg::Index(k) => path.push_str(&format!("[{k}]")),
            }
        }
        Ros1DecodeError { path, offset: self.pos, what: what.into() }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], Ros1DecodeError> {
        let input: &'a [u8] = self.input;
        let left = input.len() - self.pos;
        if n > left {
            return Err(self.error(format!("truncated: needs {n} bytes, {left} left")));
        }
        let s = &input[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u32(&mut self) -> Result<u32, Ros1DecodeError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn message(&mut self, index: usize) -> Result<(), Ros1DecodeError> {
        let ty: &'a Ros1Type = self.ty;
        let t = &ty.schema.types()[index];
        if t.fields.is_empty() {
            self.out.write_raw(&[0]);
            return Ok(());
        }
        for (k, f) in t.fields.iter().enumerate() {
            self.path.push(Seg::Field(&f.name));
            if Some(index) == ty.header && k == 0 {
                self.take(4)?; // ROS 1's Header.seq: ROS 2 has none.
            } else {
                self.field(&f.ty)?;
            }
            self.path.pop();
        }
        Ok(())
    }

    fn field(&mut self, ty: &FieldType) -> Result<(), Ros1DecodeError> {
        let count = match ty.array {
            ArrayKind::Single => return self.element(ty.base),
            ArrayKind::Fixed(n) => n,
            ArrayKind::Unbounded | ArrayKind::Bounded(_) => {
                let n = self.u32()?;
                let each = match ty.base {
                    BaseType::Primitive(p) => ros1_size(p),
                    BaseType::Message(i) => self.ty.min_size[i],
                };
                let left = self.input.len() - self.pos;
                if (n as usize).saturating_mul(each) > left {
                    return Err(self.error(format!("{n} elements of at least {each} bytes, {left} bytes left")));
                }
                self.out.write_u32(n);
                n as usize
            }
        };
        match ty.base {
            // ROS 1 reads any non-zero byte as true; CDR allows only 0 and 1.
            BaseType::Primitive(Primitive::Bool) => {
                let block = self.take(count)?;
                for &b in block {
                    self.out.write_raw(&[u8::from(b != 0)]);
                }
            }
            // Numbers: one aligned block copy (both are little-endian).
            BaseType::Primitive(p) if p != Primitive::String => {
                if count > 0 {
                    let size = ros1_size(p);
                    let block = self.take(count.saturating_mul(size))?;
                    self.out.align(size);
                    self.out.write_raw(block);
                }
            }
            base => {
                for k in 0..count {
                    self.path.push(Seg::Index(k));
                    self.element(base)?;
                    self.path.pop();
                }
            }
        }
        Ok(())
    }

    fn element(&mut self, base: BaseType) -> Result<(), Ros1DecodeError> {
        match base {
            BaseType::Message(i) => self.message(i),
            BaseType::Primitive(Primitive::String) => {
                let n = self.u32()? as usize;
                let s = self.take(n)?;
                self.out.write_u32(n as u32 + 1);
                self.out.write_raw(s);
                self.out.write_raw(&[0]);
                Ok(())
            }
            BaseType::Primitive(Primitive::Bool) => {
                let b = self.take(1)?[0];
                self.out.write_raw(&[u8::from(b != 0)]);
                Ok(())
            }
            BaseType::Primitive(p) => {
                let size = ros1_size(p);
                let v = self.take(size)?;
                self.out.align(size);
                self.out.write_raw(v);
                Ok(())
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// Migration: a decoded value written along another definition
// ---------------------------------------------------------------------------------------

/// Writes type `index` of `schema` from `value` (a decoded struct; `None`: the defaults).
fn encode_message(schema: &Schema, index: usize, value: Option<&Value>, out: &mut crate::cdr::CdrWriter) {
    let t = &schema.types()[index];
    if t.fields.is_empty() {
        out.write_raw(&[0]);
        return;
    }
    for f in &t.fields {
        let v = value.and_then(|v| v.field(&f.name)).or(f.default.as_ref());
        encode_field(schema, &f.ty, v, out);
    }
}

fn encode_field(schema: &Schema, ty: &FieldType, v: Option<&Value>, out: &mut crate::cdr::CdrWriter) {
    let single = |v: Option<&Value>, out: &mut crate::cdr::CdrWriter| match ty.base {
        BaseType::Message(i) => encode_message(schema, i, v, out),
        BaseType::Primitive(p) => encode_primitive(p, v, out),
    };
    // The elements given: an array, or the bytes of a `uint8[]`.
    let items: Vec<Option<Value>> = match v {
        Some(Value::Array(a)) => a.iter().cloned().map(Some).collect(),
        Some(Value::Bytes(b)) => b.iter().map(|&x| Some(Value::U64(x.into()))).collect(),
        _ => Vec::new(),
    };
    match ty.array {
        ArrayKind::Single => single(v, out),
        ArrayKind::Fixed(n) => {
            for k in 0..n {
                single(items.get(k).and_then(Option::as_ref), out);
            }
        }
        ArrayKind::Unbounded | ArrayKind::Bounded(_) => {
            let n = match ty.array {
                ArrayKind::Bounded(b) => items.len().min(b),
                _ => items.len(),
            };
            out.write_u32(n as u32);
            for item in items.iter().take(n) {
                single(item.as_ref(), out);
            }
        }
    }
}

fn encode_primitive(p: Primitive, v: Option<&Value>, out: &mut crate::cdr::CdrWriter) {
    let int = || match v {
        Some(Value::I64(i)) => *i as i128,
        Some(Value::U64(u)) => *u as i128,
        Some(Value::F64(f)) => *f as i128,
        Some(Value::Bool(b)) => i128::from(*b),
        _ => 0,
    };
    let float = || match v {
        Some(Value::F64(f)) => *f,
        Some(Value::I64(i)) => *i as f64,
        Some(Value::U64(u)) => *u as f64,
        _ => 0.0,
    };
    let mut put = |bytes: &[u8]| {
        out.align(bytes.len());
        out.write_raw(bytes);
    };
    match p {
        Primitive::Bool => put(&[u8::from(matches!(v, Some(Value::Bool(true))) || int() != 0)]),
        Primitive::Byte | Primitive::Char | Primitive::Uint8 => put(&[int() as u8]),
        Primitive::Int8 => put(&(int() as i8).to_le_bytes()),
        Primitive::Int16 => put(&(int() as i16).to_le_bytes()),
        Primitive::Uint16 => put(&(int() as u16).to_le_bytes()),
        Primitive::Int32 => put(&(int() as i32).to_le_bytes()),
        Primitive::Uint32 => put(&(int() as u32).to_le_bytes()),
        Primitive::Int64 => put(&(int() as i64).to_le_bytes()),
        Primitive::Uint64 => put(&(int() as u64).to_le_bytes()),
        Primitive::Float32 => put(&(float() as f32).to_le_bytes()),
        Primitive::Float64 => put(&float().to_le_bytes()),
        Primitive::String | Primitive::WString => {
            let s = match v {
                Some(Value::String(s)) => s.as_str(),
                _ => "",
            };
            out.write_str(s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RosMessage;

    const DEF: &str = "\
# every kind of field ROS 1 has
int8 A=-3
string NAME=hi there
Header header
byte b
char c
bool flag
int16 i16
uint64 u64
float32 f32
float64 f64
time t
duration d
string s
float64[3] fixed
uint8[] data
string[] names
test_pkg/Inner[] inners
Inner[2] pair
test_pkg/Empty nothing
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
================================================================================
MSG: test_pkg/Inner
uint8 tag
float64 value
================================================================================
MSG: test_pkg/Empty
";

    /// ROS 1 bytes of one `test_pkg/All`.
    fn ros1_all() -> Vec<u8> {
        let mut b = Vec::new();
        let s = |b: &mut Vec<u8>, t: &str| {
            b.extend((t.len() as u32).to_le_bytes());
            b.extend(t.as_bytes());
        };
        b.extend(7u32.to_le_bytes()); // seq
        b.extend(100u32.to_le_bytes());
        b.extend(5u32.to_le_bytes());
        s(&mut b, "map");
        b.push(0xfe); // byte -2
        b.push(200); // char
        b.push(1);
        b.extend((-300i16).to_le_bytes());
        b.extend(u64::MAX.to_le_bytes());
        b.extend(1.5f32.to_le_bytes());
        b.extend((-2.25f64).to_le_bytes());
        b.extend(9u32.to_le_bytes());
        b.extend(10u32.to_le_bytes());
        b.extend((-1i32).to_le_bytes());
        b.extend(11i32.to_le_bytes());
        s(&mut b, "odd");
        for v in [1.0f64, 2.0, 3.0] {
            b.extend(v.to_le_bytes());
        }
        b.extend(3u32.to_le_bytes());
        b.extend([1, 2, 3]);
        b.extend(2u32.to_le_bytes());
        s(&mut b, "");
        s(&mut b, "xyz");
        b.extend(1u32.to_le_bytes());
        b.push(4);
        b.extend(0.5f64.to_le_bytes());
        for k in 0..2u8 {
            b.push(k);
            b.extend(f64::from(k).to_le_bytes());
        }
        b
    }

    #[test]
    fn every_field_kind_transcodes_and_decodes_by_the_ros2_text() {
        let t = Ros1Type::new("test_pkg/All", DEF).expect("definition");
        assert_eq!(t.ros2_name(), "test_pkg/msg/All");
        let text = t.ros2_text();
        assert!(text.contains("int8 b\n") && text.contains("uint8 c\n"), "{text}");
        assert!(text.contains("int8 A=-3\n") && text.contains("string NAME=\"hi there\"\n"), "{text}");
        assert!(text.contains("MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"), "{text}");
        let cdr = t.to_cdr(&ros1_all()).expect("transcode");
        let ros2 = Schema::parse("test_pkg/msg/All", text).expect("ros2 text");
        let v = ros2.decode(&cdr).expect("decode");
        assert_eq!(v.at("header.stamp.sec").and_then(Value::as_i64), Some(100));
        assert_eq!(v.at("header.stamp.nanosec").and_then(Value::as_u64), Some(5));
        assert_eq!(v.at("header.frame_id").and_then(Value::as_str), Some("map"));
        assert!(v.at("header.seq").is_none());
        assert_eq!(v.at("b").and_then(Value::as_i64), Some(-2));
        assert_eq!(v.at("c").and_then(Value::as_u64), Some(200));
        assert_eq!(v.at("flag").and_then(Value::as_bool), Some(true));
        assert_eq!(v.at("i16").and_then(Value::as_i64), Some(-300));
        assert_eq!(v.at("u64").and_then(Value::as_u64), Some(u64::MAX));
        assert_eq!(v.at("f32").and_then(Value::as_f64), Some(1.5));
        assert_eq!(v.at("f64").and_then(Value::as_f64), Some(-2.25));
        assert_eq!(v.at("t.sec").and_then(Value::as_i64), Some(9));
        assert_eq!(v.at("d.sec").and_then(Value::as_i64), Some(-1));
        assert_eq!(v.at("d.nanosec").and_then(Value::as_u64), Some(11));
        assert_eq!(v.at("s").and_then(Value::as_str), Some("odd"));
        assert_eq!(v.at("fixed[2]").and_then(Value::as_f64), Some(3.0));
        assert_eq!(v.at("data").and_then(Value::as_bytes), Some(&[1u8, 2, 3][..]));
        assert_eq!(v.at("names[1]").and_then(Value::as_str), Some("xyz"));
        assert_eq!(v.at("inners[0].value").and_then(Value::as_f64), Some(0.5));
        assert_eq!(v.at("pair[1].tag").and_then(Value::as_u64), Some(1));
        assert_eq!(v.at("nothing"), Some(&Value::Struct(Vec::new())));
    }

    #[test]
    fn known_types_take_this_crates_ros2_definition() {
        let def = "Header header\nfloat64[9] K\nstring distortion_model\n\
            ================================================================================\nMSG: std_msgs/Header\n\
            uint32 seq\ntime stamp\nstring frame_id\n";
        // Not CameraInfo's layout but its fields by name: migrated to tjy's CameraInfo.
        let t = Ros1Type::new("sensor_msgs/CameraInfo", def).expect("def");
        assert_eq!(t.ros2_text(), crate::CameraInfo::DESCRIPTOR.schema_text());
        let mut b = [1u32, 2, 3, 3].iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>();
        b.extend(b"cam");
        for k in 0..9 {
            b.extend(f64::from(k).to_le_bytes());
        }
        b.extend(5u32.to_le_bytes());
        b.extend(b"plumb");
        let m = crate::CameraInfo::from_cdr(&t.to_cdr(&b).expect("migrated")).expect("typed decode");
        assert_eq!((m.header.frame_id.as_str(), m.k[8], m.distortion_model.as_str()), ("cam", 8.0, "plumb"));
        assert_eq!((m.width, m.d.len()), (0, 0), "fields ROS 1 did not have take their defaults");
        // A field of another kind (a string where tjy has numbers): the ROS 1 layout stays.
        let odd = "string k\n";
        let t = Ros1Type::new("sensor_msgs/CameraInfo", odd).expect("def");
        assert_eq!(t.ros2_text(), "string k\n");
        let imu = "Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n\
            geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n\
            geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n\
            ================================================================================\nMSG: std_msgs/Header\n\
            uint32 seq\ntime stamp\nstring frame_id\n\
            ================================================================================\nMSG: geometry_msgs/Quaternion\n\
            float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n\
            ================================================================================\nMSG: geometry_msgs/Vector3\n\
            float64 x\nfloat64 y\nfloat64 z\n";
        let t = Ros1Type::new("sensor_msgs/Imu", imu).expect("imu");
        assert_eq!(t.ros2_text(), crate::Imu::DESCRIPTOR.schema_text());
        let mut b = Vec::new();
        b.extend(1u32.to_le_bytes());
        b.extend(3u32.to_le_bytes());
        b.extend(4u32.to_le_bytes());
        b.extend(3u32.to_le_bytes());
        b.extend(b"imu");
        for k in 0..(4 + 9 + 3 + 9 + 3 + 9) {
            b.extend(f64::from(k).to_le_bytes());
        }
        let m = crate::Imu::from_cdr(&t.to_cdr(&b).expect("cdr")).expect("typed decode");
        assert_eq!((m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id.as_str()), (3, 4, "imu"));
        assert_eq!(m.orientation.w, 3.0);
        assert_eq!(m.linear_acceleration_covariance[8], 36.0);
    }

    #[test]
    fn every_truncation_and_overrun_is_a_named_error() {
        let t = Ros1Type::new("test_pkg/All", DEF).expect("definition");
        let all = ros1_all();
        for n in 0..all.len() {
            let e = t.to_cdr(&all[..n]).expect_err("truncated");
            assert!(e.offset <= n, "{e}");
        }
        let e = t.to_cdr(&[all.clone(), vec![0]].concat()).expect_err("left over");
        assert!(e.what.contains("left over"), "{e}");
        // A count far past the end: refused before anything is allocated.
        let mut huge = all.clone();
        let at = all.windows(7).position(|w| w == [3, 0, 0, 0, 1, 2, 3]).expect("the data field");
        huge[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = t.to_cdr(&huge).expect_err("huge count");
        assert!(e.path.ends_with(".data") && e.what.contains("elements"), "{e}");
        // A ROS 1 bool of any non-zero byte is true: CDR's 1 (found by the ros1_cdr fuzzer).
        let b = Ros1Type::new("a/B", "bool x\nbool[] xs\n").expect("def");
        let cdr = b.to_cdr(&[16, 2, 0, 0, 0, 0, 200]).expect("bools");
        assert_eq!(cdr[4..], [1, 0, 0, 0, 2, 0, 0, 0, 0, 1]);
        assert!(Schema::parse(b.ros2_name(), b.ros2_text()).expect("text").decode(&cdr).is_ok());
        assert!(Ros1Type::new("a/B", "wstring w\n").is_err());
        assert!(Ros1Type::new("a/B", "int32[<=3] v\n").is_err());
    }
}
