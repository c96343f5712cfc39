//! Messages of any type, decoded from their schema text alone: what a bag reader needs for
//! the types this crate does not define (service events, test types, other packages).
//!
//! [`Schema::parse`] reads a `ros2msg` schema as MCAP and rosbag2 store it: the main
//! type's `.msg` text, then for each type it uses a line of `=` characters, `MSG: pkg/Type`
//! and that type's text. Comments, constants, default values, bounded strings, fixed,
//! bounded and unbounded arrays, the ROS 1 `time`/`duration` aliases and `Header` are
//! understood. A service event whose schema is the bare `.srv` text (request `---`
//! response, as rosbag2 records `*/_service_event` topics) becomes the event type rosidl
//! generates for it. Sub-types missing from the text are taken from a small built-in set
//! (`builtin_interfaces/Time`, `Duration`, `service_msgs/ServiceEventInfo`); any other
//! missing type is an error naming the field and line that use it.
//!
//! [`Schema::decode`] walks a CDR buffer (XCDR1, either byte order) along the schema into a
//! [`Value`] tree, which [`Value::to_json`] turns into JSON.
//!
//! Invariants:
//! - type names are canonical `pkg/Name`: `pkg/msg/Name`, `pkg/srv/Name` and a bare
//!   `Name` inside package `pkg` all name the same type;
//! - a parsed schema is closed (every referenced type resolved), acyclic and at most
//!   [`MAX_NESTING`] types deep, so decoding recurses as deep as the schema, never as deep
//!   as the data says;
//! - alignment is relative to the first byte after the 4-byte encapsulation header;
//!   primitives align to their size (8-byte types to 8); numeric sequences align only when
//!   they have elements (as [`crate::cdr`] and every ROS 2 serialiser do);
//! - decoding never panics, and a sequence count is checked against the bytes left (each
//!   element's smallest encoding) before anything is allocated for it;
//! - errors are [`CdrError`]s naming the field path and the byte offset in the whole
//!   buffer, header included, as the typed decoders' errors do.

use crate::cdr::{CdrError, CdrErrorKind};
use crate::message::RosMessage;
use std::collections::HashMap;
use std::fmt;

/// How many message types deep a schema may nest (ROS messages nest a handful deep; the
/// limit keeps a hostile schema from exhausting the stack while decoding).
pub const MAX_NESTING: usize = 64;

/// A schema that cannot be used: which type, which line of the schema text (1-based; 0
/// for the built-in definitions and synthesised types), and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaError {
    pub type_name: String,
    pub line: usize,
    pub message: String,
}

impl SchemaError {
    fn new(type_name: &str, line: usize, message: impl Into<String>) -> Self {
        Self { type_name: type_name.to_string(), line, message: message.into() }
    }
}

impl fmt::Display for SchemaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.line > 0 {
            write!(f, "schema of {}, line {}: {}", self.type_name, self.line, self.message)
        } else {
            write!(f, "schema of {}: {}", self.type_name, self.message)
        }
    }
}

impl std::error::Error for SchemaError {}

/// The primitive types of the `.msg` format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Primitive {
    Bool,
    Byte,
    Char,
    Int8,
    Uint8,
    Int16,
    Uint16,
    Int32,
    Uint32,
    Int64,
    Uint64,
    Float32,
    Float64,
    String,
    WString,
}

impl Primitive {
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "bool" => Self::Bool,
            "byte" => Self::Byte,
            "char" => Self::Char,
            "int8" => Self::Int8,
            "uint8" => Self::Uint8,
            "int16" => Self::Int16,
            "uint16" => Self::Uint16,
            "int32" => Self::Int32,
            "uint32" => Self::Uint32,
            "int64" => Self::Int64,
            "uint64" => Self::Uint64,
            "float32" => Self::Float32,
            "float64" => Self::Float64,
            "string" => Self::String,
            "wstring" => Self::WString,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "bool",
            Self::Byte => "byte",
            Self::Char => "char",
            Self::Int8 => "int8",
            Self::Uint8 => "uint8",
            Self::Int16 => "int16",
            Self::Uint16 => "uint16",
            Self::Int32 => "int32",
            Self::Uint32 => "uint32",
            Self::Int64 => "int64",
            Self::Uint64 => "uint64",
            Self::Float32 => "float32",
            Self::Float64 => "float64",
            Self::String => "string",
            Self::WString => "wstring",
        }
    }

    /// `byte` and `uint8`: their arrays decode to [`Value::Bytes`].
    pub fn is_byte(self) -> bool {
        matches!(self, Self::Byte | Self::Uint8)
    }

    /// The smallest encoding of one value: a string is at least its length and the NUL.
    fn min_size(self) -> u64 {
        match self {
            Self::Bool | Self::Byte | Self::Char | Self::Int8 | Self::Uint8 => 1,
            Self::Int16 | Self::Uint16 => 2,
            Self::Int32 | Self::Uint32 | Self::Float32 | Self::WString => 4,
            Self::Int64 | Self::Uint64 | Self::Float64 => 8,
            Self::String => 5,
        }
    }
}

/// What one element of a field is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BaseType {
    Primitive(Primitive),
    /// Index into [`Schema::types`].
    Message(usize),
}

/// Whether a field is one value or an array, and which kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArrayKind {
    Single,
    /// `T[N]`: exactly N elements, no count on the wire.
    Fixed(usize),
    /// `T[]`: a `u32` count, then the elements.
    Unbounded,
    /// `T[<=N]`: as `T[]`, at most N elements.
    Bounded(usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldType {
    pub base: BaseType,
    /// `string<=N` / `wstring<=N`.
    pub string_bound: Option<usize>,
    pub array: ArrayKind,
}

/// One field of a message type.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    pub name: String,
    pub ty: FieldType,
    /// The default value the `.msg` text gives (`int32 x 5`), if any.
    pub default: Option<Value>,
    /// Line in the schema text (0 for built-in and synthesised types).
    pub line: usize,
}

/// A named constant (`int32 FOO=1`): part of the type, not of its messages.
#[derive(Debug, Clone, PartialEq)]
pub struct Constant {
    pub name: String,
    pub ty: Primitive,
    pub value: Value,
    pub line: usize,
}

/// One message type of a schema.
#[derive(Debug, Clone, PartialEq)]
pub struct MessageType {
    /// Canonical `pkg/Name`.
    pub name: String,
    /// Line of the schema text where the definition starts (0: built in or synthesised).
    pub line: usize,
    pub fields: Vec<Field>,
    pub constants: Vec<Constant>,
    /// Smallest encoding of one message, in bytes (bounds sequence counts).
    min_size: u64,
}

impl MessageType {
    /// `Name` of `pkg/Name`.
    pub fn short_name(&self) -> &str {
        self.name.rsplit('/').next().unwrap_or(&self.name)
    }

    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.iter().find(|f| f.name == name)
    }

    pub fn constant(&self, name: &str) -> Option<&Constant> {
        self.constants.iter().find(|c| c.name == name)
    }
}

/// A decoded value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Bool(bool),
    /// Every signed integer type.
    I64(i64),
    /// Every unsigned integer type, `byte` and `char`.
    U64(u64),
    /// `float64`, and `float32` widened (exactly).
    F64(f64),
    /// `string` and `wstring`.
    String(String),
    /// An array or sequence of `uint8` / `byte`, kept as bytes.
    Bytes(Vec<u8>),
    Array(Vec<Value>),
    /// Fields in declaration order.
    Struct(Vec<(String, Value)>),
}

impl Value {
    /// A struct's field by name.
    pub fn field(&self, name: &str) -> Option<&Value> {
        match self {
            Value::Struct(fields) => fields.iter().find(|(n, _)| n == name).map(|(_, v)| v),
            _ => None,
        }
    }

    /// A value by path: `header.stamp.sec`, `fields[1].name`.
    pub fn at(&self, path: &str) -> Option<&Value> {
        let mut v = self;
        for part in path.split('.') {
            let (name, mut rest) = match part.find('[') {
                Some(i) => (&part[..i], &part[i..]),
                None => (part, ""),
            };
            if !name.is_empty() {
                v = v.field(name)?;
            }
            while let Some(r) = rest.strip_prefix('[') {
                let end = r.find(']')?;
                let i: usize = r[..end].parse().ok()?;
                v = match v {
                    Value::Array(items) => items.get(i)?,
                    _ => return None,
                };
                rest = &r[end + 1..];
            }
        }
        Some(v)
    }

    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }

    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::I64(i) => Some(*i),
            Value::U64(u) => i64::try_from(*u).ok(),
            _ => None,
        }
    }

    pub fn as_u64(&self) -> Option<u64> {
        match self {
            Value::U64(u) => Some(*u),
            Value::I64(i) => u64::try_from(*i).ok(),
            _ => None,
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::F64(f) => Some(*f),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_bytes(&self) -> Option<&[u8]> {
        match self {
            Value::Bytes(b) => Some(b),
            _ => None,
        }
    }

    pub fn as_array(&self) -> Option<&[Value]> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    /// JSON: structs are objects, arrays and bytes are arrays (bytes as numbers), integers
    /// are exact, floats are numbers except NaN and the infinities, which JSON cannot
    /// write: they become the strings `"NaN"`, `"Infinity"` and `"-Infinity"`.
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::Value as J;
        match self {
            Value::Bool(b) => J::Bool(*b),
            Value::I64(i) => J::from(*i),
            Value::U64(u) => J::from(*u),
            Value::F64(f) => float_json(*f),
            Value::String(s) => J::String(s.clone()),
            Value::Bytes(b) => J::Array(b.iter().map(|&x| J::from(x)).collect()),
            Value::Array(items) => J::Array(items.iter().map(Value::to_json).collect()),
            Value::Struct(fields) => J::Object(fields.iter().map(|(k, v)| (k.clone(), v.to_json())).collect()),
        }
    }
}

fn float_json(f: f64) -> serde_json::Value {
    match serde_json::Number::from_f64(f) {
        Some(n) => serde_json::Value::Number(n),
        None if f.is_nan() => "NaN".into(),
        None if f > 0.0 => "Infinity".into(),
        None => "-Infinity".into(),
    }
}

/// A parsed, resolved schema: the root type and every type it uses.
#[derive(Debug, Clone)]
pub struct Schema {
    types: Vec<MessageType>,
    root: usize,
}

// ---------------------------------------------------------------------------------------
// Parsing
// ---------------------------------------------------------------------------------------

/// Definitions used when a schema refers to them without including them.
fn builtin_text(name: &str) -> Option<&'static str> {
    Some(match name {
        "builtin_interfaces/Time" => <crate::Time as RosMessage>::DESCRIPTOR.text,
        "builtin_interfaces/Duration" => <crate::Duration as RosMessage>::DESCRIPTOR.text,
        // service_msgs/msg/ServiceEventInfo (Iron and later): the header of every
        // service event message.
        "service_msgs/ServiceEventInfo" => {
            "uint8 REQUEST_SENT = 0\nuint8 REQUEST_RECEIVED = 1\nuint8 RESPONSE_SENT = 2\n\
             uint8 RESPONSE_RECEIVED = 3\nuint8 event_type\nbuiltin_interfaces/Time stamp\n\
             char[16] client_gid\nint64 sequence_number\n"
        }
        _ => return None,
    })
}

#[derive(Debug, Clone, PartialEq)]
enum RawBase {
    Primitive(Primitive),
    Named(String),
}

#[derive(Debug, Clone)]
struct RawField {
    name: String,
    base: RawBase,
    string_bound: Option<usize>,
    array: ArrayKind,
    default: Option<Value>,
    line: usize,
}

#[derive(Debug, Clone)]
struct RawType {
    name: String,
    line: usize,
    fields: Vec<RawField>,
    constants: Vec<Constant>,
}

impl RawType {
    /// Same fields and constants (lines and comments aside): a type repeated in a schema
    /// (some rosbag2 versions write a dependency once per use) is harmless.
    fn same_definition(&self, other: &RawType) -> bool {
        self.fields.len() == other.fields.len()
            && self.constants.len() == other.constants.len()
            && self.fields.iter().zip(&other.fields).all(|(a, b)| {
                a.name == b.name
                    && a.base == b.base
                    && a.string_bound == b.string_bound
                    && a.array == b.array
                    && a.default == b.default
            })
            && self
                .constants
                .iter()
                .zip(&other.constants)
                .all(|(a, b)| a.name == b.name && a.ty == b.ty && a.value == b.value)
    }
}

struct Block<'a> {
    /// Canonical name.
    name: String,
    line: usize,
    lines: Vec<(usize, &'a str)>,
}

fn is_identifier(s: &str) -> bool {
    let mut chars = s.chars();
    chars.next().is_some_and(|c| c.is_ascii_alphabetic()) && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// `pkg/Name` for a type reference; `pkg` is the package of the type that refers to it
/// (none for the schema's own name).
fn canonical_name(raw: &str, pkg: Option<&str>) -> Result<String, String> {
    match raw {
        "Header" => return Ok("std_msgs/Header".into()),
        "time" => return Ok("builtin_interfaces/Time".into()),
        "duration" => return Ok("builtin_interfaces/Duration".into()),
        _ => {}
    }
    let parts: Vec<&str> = raw.split('/').collect();
    let (p, n) = match parts.as_slice() {
        [n] => match pkg {
            Some(p) => (p, *n),
            None => return Err(format!("type name `{raw}` has no package (expected pkg/Name)")),
        },
        [p, n] => (*p, *n),
        [p, "msg" | "srv" | "action", n] => (*p, *n),
        _ => return Err(format!("`{raw}` is not a type name (expected pkg/Name or pkg/msg/Name)")),
    };
    if !is_identifier(p) || !is_identifier(n) {
        return Err(format!("`{raw}` is not a type name (expected pkg/Name or pkg/msg/Name)"));
    }
    Ok(format!("{p}/{n}"))
}

fn package_of(name: &str) -> &str {
    name.split('/').next().unwrap_or(name)
}

/// The text up to a `#` that is not inside a quoted value.
fn strip_comment(line: &str) -> &str {
    let mut quotes = Quotes::default();
    let mut prev = ' ';
    for (i, c) in line.char_indices() {
        if !quotes.inside(c) {
            if c == '#' {
                return &line[..i];
            }
            // A quote opens a quoted value only where a value starts, so that an
            // apostrophe inside an unquoted string default does not hide a comment.
            if (c == '"' || c == '\'') && (prev.is_whitespace() || matches!(prev, '=' | '[' | ',')) {
                quotes.open = Some(c);
            }
        }
        prev = c;
    }
    line
}

/// Whether a left-to-right scan is inside a quoted value (with backslash escapes).
#[derive(Default)]
struct Quotes {
    open: Option<char>,
    escaped: bool,
}

impl Quotes {
    /// Feed `c`: true when it belongs to a quoted value (the closing quote included).
    fn inside(&mut self, c: char) -> bool {
        let Some(q) = self.open else { return false };
        if self.escaped {
            self.escaped = false;
        } else if c == '\\' {
            self.escaped = true;
        } else if c == q {
            self.open = None;
        }
        true
    }
}

fn split_blocks<'a>(root: &str, text: &'a str) -> Result<Vec<Block<'a>>, SchemaError> {
    let mut blocks = vec![Block { name: root.to_string(), line: 1, lines: Vec::new() }];
    let mut separator: Option<usize> = None;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        let t = line.trim();
        if let Some(sep) = separator {
            if t.is_empty() {
                continue;
            }
            let current = blocks.last().map(|b| b.name.as_str()).unwrap_or(root);
            let Some(rest) = t.strip_prefix("MSG:") else {
                return Err(SchemaError::new(
                    current,
                    n,
                    format!("expected `MSG: pkg/Type` after the separator on line {sep}, found `{t}`"),
                ));
            };
            let name = canonical_name(rest.trim(), None).map_err(|m| SchemaError::new(current, n, m))?;
            blocks.push(Block { name, line: n, lines: Vec::new() });
            separator = None;
            continue;
        }
        if t.len() >= 3 && t.bytes().all(|b| b == b'=') {
            separator = Some(n);
            continue;
        }
        if let Some(b) = blocks.last_mut() {
            b.lines.push((n, line));
        }
    }
    if let Some(sep) = separator {
        let current = blocks.last().map(|b| b.name.as_str()).unwrap_or(root);
        return Err(SchemaError::new(current, sep, "separator line not followed by `MSG: pkg/Type`"));
    }
    Ok(blocks)
}

/// One block's types: one, or three for a service event given as `.srv` text.
fn parse_block(block: &Block<'_>) -> Result<Vec<RawType>, SchemaError> {
    let mut sections: Vec<Vec<(usize, &str)>> = vec![Vec::new()];
    let mut dividers = Vec::new();
    for &(n, line) in &block.lines {
        if strip_comment(line).trim() == "---" {
            dividers.push(n);
            sections.push(Vec::new());
        } else if let Some(s) = sections.last_mut() {
            s.push((n, line));
        }
    }
    let name = block.name.as_str();
    match sections.as_slice() {
        [only] => Ok(vec![parse_type(name, block.line, only)?]),
        [request, response] => {
            let pkg = package_of(name);
            let short = name.rsplit('/').next().unwrap_or(name);
            if let Some(service) = short.strip_suffix("_Event") {
                // What rosidl generates for `<service>_Event` (Iron and later).
                let req = format!("{pkg}/{service}_Request");
                let resp = format!("{pkg}/{service}_Response");
                let field = |fname: &str, ty: &str, array| RawField {
                    name: fname.into(),
                    base: RawBase::Named(ty.into()),
                    string_bound: None,
                    array,
                    default: None,
                    line: block.line,
                };
                let event = RawType {
                    name: name.to_string(),
                    line: block.line,
                    fields: vec![
                        field("info", "service_msgs/ServiceEventInfo", ArrayKind::Single),
                        field("request", &req, ArrayKind::Bounded(1)),
                        field("response", &resp, ArrayKind::Bounded(1)),
                    ],
                    constants: Vec::new(),
                };
                Ok(vec![event, parse_type(&req, block.line, request)?, parse_type(&resp, dividers[0], response)?])
            } else if short.ends_with("_Request") {
                Ok(vec![parse_type(name, block.line, request)?])
            } else if short.ends_with("_Response") {
                Ok(vec![parse_type(name, dividers[0], response)?])
            } else {
                Err(SchemaError::new(
                    name,
                    dividers[0],
                    "a service definition (`---`) for a type that is not a service event, request or response",
                ))
            }
        }
        _ => Err(SchemaError::new(
            name,
            dividers.get(1).copied().unwrap_or(block.line),
            "action definitions (two `---` dividers) are not supported",
        )),
    }
}

fn parse_type(name: &str, line: usize, lines: &[(usize, &str)]) -> Result<RawType, SchemaError> {
    let pkg = package_of(name);
    let mut t = RawType { name: name.to_string(), line, fields: Vec::new(), constants: Vec::new() };
    for &(n, raw) in lines {
        let text = strip_comment(raw).trim();
        if text.is_empty() {
            continue;
        }
        let err = |m: String| SchemaError::new(name, n, m);
        let (ty_tok, rest) = match text.find(char::is_whitespace) {
            Some(i) => (&text[..i], text[i..].trim_start()),
            None => return Err(err(format!("expected `type name`, found `{text}`"))),
        };
        let name_len = rest.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(rest.len());
        let fname = &rest[..name_len];
        if !is_identifier(fname) {
            return Err(err(format!("expected a field or constant name after `{ty_tok}`, found `{rest}`")));
        }
        let after = &rest[name_len..];
        let (base, string_bound, array) = parse_type_token(ty_tok, pkg).map_err(err)?;
        if let Some(value) = after.trim_start().strip_prefix('=') {
            let RawBase::Primitive(p) = base else {
                return Err(err(format!("constant `{fname}` must have a primitive type, not `{ty_tok}`")));
            };
            if array != ArrayKind::Single {
                return Err(err(format!("constant `{fname}` cannot be an array")));
            }
            let value =
                parse_scalar(p, string_bound, value.trim()).map_err(|m| err(format!("constant `{fname}`: {m}")))?;
            if t.constants.iter().any(|c| c.name == fname) {
                return Err(err(format!("constant `{fname}` is defined twice")));
            }
            t.constants.push(Constant { name: fname.into(), ty: p, value, line: n });
            continue;
        }
        let default = if after.is_empty() {
            None
        } else if !after.starts_with(char::is_whitespace) {
            return Err(err(format!("unexpected `{after}` after field name `{fname}`")));
        } else {
            let text = after.trim();
            let RawBase::Primitive(p) = base else {
                return Err(err(format!("field `{fname}` of message type `{ty_tok}` cannot have a default value")));
            };
            Some(parse_default(p, string_bound, array, text).map_err(|m| err(format!("default of `{fname}`: {m}")))?)
        };
        if t.fields.iter().any(|f| f.name == fname) {
            return Err(err(format!("field `{fname}` is defined twice")));
        }
        t.fields.push(RawField { name: fname.into(), base, string_bound, array, default, line: n });
    }
    Ok(t)
}

fn parse_type_token(tok: &str, pkg: &str) -> Result<(RawBase, Option<usize>, ArrayKind), String> {
    let (base_tok, array) = match tok.find('[') {
        Some(open) => {
            let Some(inner) = tok[open + 1..].strip_suffix(']') else {
                return Err(format!("`{tok}`: an array type ends with `]`"));
            };
            let array = if inner.is_empty() {
                ArrayKind::Unbounded
            } else if let Some(bound) = inner.strip_prefix("<=") {
                ArrayKind::Bounded(bound.parse().map_err(|_| format!("`{tok}`: bad array bound `{bound}`"))?)
            } else {
                let n: usize = inner.parse().map_err(|_| format!("`{tok}`: bad array size `{inner}`"))?;
                if n == 0 || n > u32::MAX as usize {
                    return Err(format!("`{tok}`: array size must be between 1 and {}", u32::MAX));
                }
                ArrayKind::Fixed(n)
            };
            (&tok[..open], array)
        }
        None => (tok, ArrayKind::Single),
    };
    for (prefix, p) in [("string<=", Primitive::String), ("wstring<=", Primitive::WString)] {
        if let Some(bound) = base_tok.strip_prefix(prefix) {
            let b = bound.parse().map_err(|_| format!("`{tok}`: bad string bound `{bound}`"))?;
            return Ok((RawBase::Primitive(p), Some(b), array));
        }
    }
    if let Some(p) = Primitive::from_name(base_tok) {
        return Ok((RawBase::Primitive(p), None, array));
    }
    Ok((RawBase::Named(canonical_name(base_tok, Some(pkg))?), None, array))
}

fn parse_int(text: &str) -> Option<i128> {
    let (neg, digits) = match text.strip_prefix('-') {
        Some(d) => (true, d),
        None => (false, text.strip_prefix('+').unwrap_or(text)),
    };
    let lower = digits.to_ascii_lowercase();
    let magnitude = if let Some(h) = lower.strip_prefix("0x") {
        i128::from_str_radix(h, 16).ok()?
    } else if let Some(b) = lower.strip_prefix("0b") {
        i128::from_str_radix(b, 2).ok()?
    } else if let Some(o) = lower.strip_prefix("0o") {
        i128::from_str_radix(o, 8).ok()?
    } else if !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()) {
        digits.parse().ok()?
    } else {
        return None;
    };
    Some(if neg { -magnitude } else { magnitude })
}

fn unquote(text: &str) -> String {
    let mut chars = text.chars();
    let first = chars.next();
    let quoted = matches!(first, Some('"' | '\'')) && text.len() >= 2 && text.ends_with(first.unwrap_or(' '));
    if !quoted {
        return text.to_string();
    }
    let inner = &text[1..text.len() - 1];
    let mut out = String::with_capacity(inner.len());
    let mut it = inner.chars();
    while let Some(c) = it.next() {
        if c != '\\' {
            out.push(c);
            continue;
        }
        match it.next() {
            Some('n') => out.push('\n'),
            Some('t') => out.push('\t'),
            Some('r') => out.push('\r'),
            Some('0') => out.push('\0'),
            Some(other) => out.push(other),
            None => out.push('\\'),
        }
    }
    out
}

fn parse_scalar(p: Primitive, string_bound: Option<usize>, text: &str) -> Result<Value, String> {
    let int = |min: i128, max: i128| -> Result<i128, String> {
        let v = parse_int(text).ok_or_else(|| format!("`{text}` is not an integer"))?;
        if v < min || v > max {
            return Err(format!("{v} is out of range for {}", p.name()));
        }
        Ok(v)
    };
    Ok(match p {
        Primitive::Bool => match text.to_ascii_lowercase().as_str() {
            "true" | "1" => Value::Bool(true),
            "false" | "0" => Value::Bool(false),
            _ => return Err(format!("`{text}` is not a bool (true or false)")),
        },
        Primitive::Byte | Primitive::Char | Primitive::Uint8 => Value::U64(int(0, u8::MAX.into())? as u64),
        Primitive::Uint16 => Value::U64(int(0, u16::MAX.into())? as u64),
        Primitive::Uint32 => Value::U64(int(0, u32::MAX.into())? as u64),
        Primitive::Uint64 => Value::U64(int(0, u64::MAX.into())? as u64),
        Primitive::Int8 => Value::I64(int(i8::MIN.into(), i8::MAX.into())? as i64),
        Primitive::Int16 => Value::I64(int(i16::MIN.into(), i16::MAX.into())? as i64),
        Primitive::Int32 => Value::I64(int(i32::MIN.into(), i32::MAX.into())? as i64),
        Primitive::Int64 => Value::I64(int(i64::MIN.into(), i64::MAX.into())? as i64),
        Primitive::Float32 | Primitive::Float64 => {
            let v: f64 = text.parse().map_err(|_| format!("`{text}` is not a number"))?;
            if p == Primitive::Float32 {
                if v.is_finite() && v.abs() > f64::from(f32::MAX) {
                    return Err(format!("{v} is out of range for float32"));
                }
                Value::F64(f64::from(v as f32))
            } else {
                Value::F64(v)
            }
        }
        Primitive::String | Primitive::WString => {
            let s = unquote(text);
            if let Some(b) = string_bound {
                let n = s.chars().count();
                if n > b {
                    return Err(format!("string of {n} characters exceeds its bound of {b}"));
                }
            }
            Value::String(s)
        }
    })
}

/// Split `a, "b, c", d` at the commas outside quotes.
fn split_items(inner: &str) -> Vec<&str> {
    let mut items = Vec::new();
    let mut quotes = Quotes::default();
    let mut start = 0;
    for (i, c) in inner.char_indices() {
        if quotes.inside(c) {
            continue;
        }
        if c == '"' || c == '\'' {
            quotes.open = Some(c);
        } else if c == ',' {
            items.push(inner[start..i].trim());
            start = i + 1;
        }
    }
    items.push(inner[start..].trim());
    items
}

fn parse_default(p: Primitive, string_bound: Option<usize>, array: ArrayKind, text: &str) -> Result<Value, String> {
    if array == ArrayKind::Single {
        return parse_scalar(p, string_bound, text);
    }
    let Some(inner) = text.strip_prefix('[').and_then(|t| t.strip_suffix(']')) else {
        return Err(format!("`{text}` is not an array value `[a, b, ...]`"));
    };
    let items: Vec<&str> = if inner.trim().is_empty() { Vec::new() } else { split_items(inner) };
    match array {
        ArrayKind::Fixed(n) if items.len() != n => {
            return Err(format!("{} values for an array of {n}", items.len()));
        }
        ArrayKind::Bounded(n) if items.len() > n => {
            return Err(format!("{} values for an array of at most {n}", items.len()));
        }
        _ => {}
    }
    let values = items.iter().map(|t| parse_scalar(p, string_bound, t)).collect::<Result<Vec<_>, _>>()?;
    if p.is_byte() {
        return Ok(Value::Bytes(values.iter().filter_map(|v| v.as_u64()).map(|u| u as u8).collect()));
    }
    Ok(Value::Array(values))
}

impl Schema {
    /// Parse a `ros2msg` schema: `type_name` is the MCAP schema name
    /// (`sensor_msgs/msg/PointCloud2`, `example_interfaces/srv/AddTwoInts_Event`).
    pub fn parse(type_name: &str, text: &str) -> Result<Schema, SchemaError> {
        let root = canonical_name(type_name.trim(), None).map_err(|m| SchemaError::new(type_name, 0, m))?;
        let mut raws: Vec<RawType> = Vec::new();
        let mut index: HashMap<String, usize> = HashMap::new();
        let mut add = |t: RawType, raws: &mut Vec<RawType>| -> Result<(), SchemaError> {
            if let Some(&i) = index.get(&t.name) {
                if raws[i].same_definition(&t) {
                    return Ok(());
                }
                return Err(SchemaError::new(
                    &t.name,
                    t.line,
                    format!("defined again differently (first definition on line {})", raws[i].line),
                ));
            }
            index.insert(t.name.clone(), raws.len());
            raws.push(t);
            Ok(())
        };
        for block in split_blocks(&root, text)? {
            for t in parse_block(&block)? {
                add(t, &mut raws)?;
            }
        }
        // Built-in definitions for referenced types the text leaves out; the loop also
        // resolves what those refer to.
        let mut i = 0;
        while i < raws.len() {
            let missing: Vec<(String, String, usize)> = raws[i]
                .fields
                .iter()
                .filter_map(|f| match &f.base {
                    RawBase::Named(n) if !raws.iter().any(|t| &t.name == n) => {
                        Some((n.clone(), f.name.clone(), f.line))
                    }
                    _ => None,
                })
                .collect();
            for (n, field, line) in missing {
                if raws.iter().any(|t| t.name == n) {
                    continue;
                }
                let Some(text) = builtin_text(&n) else {
                    return Err(SchemaError::new(
                        &raws[i].name,
                        line,
                        format!("field `{field}` uses type `{n}`, which the schema does not define"),
                    ));
                };
                let lines: Vec<(usize, &str)> = text.lines().map(|l| (0, l)).collect();
                let t = parse_type(&n, 0, &lines)?;
                add(t, &mut raws)?;
            }
            i += 1;
        }
        let index: HashMap<&str, usize> = raws.iter().enumerate().map(|(i, t)| (t.name.as_str(), i)).collect();
        let mut types = Vec::with_capacity(raws.len());
        for t in &raws {
            let mut fields = Vec::with_capacity(t.fields.len());
            for f in &t.fields {
                let base = match &f.base {
                    RawBase::Primitive(p) => BaseType::Primitive(*p),
                    RawBase::Named(n) => match index.get(n.as_str()) {
                        Some(&i) => BaseType::Message(i),
                        None => {
                            return Err(SchemaError::new(
                                &t.name,
                                f.line,
                                format!("field `{}`: unknown type `{n}`", f.name),
                            ))
                        }
                    },
                };
                fields.push(Field {
                    name: f.name.clone(),
                    ty: FieldType { base, string_bound: f.string_bound, array: f.array },
                    default: f.default.clone(),
                    line: f.line,
                });
            }
            types.push(MessageType {
                name: t.name.clone(),
                line: t.line,
                fields,
                constants: t.constants.clone(),
                min_size: 0,
            });
        }
        let root_index = index.get(root.as_str()).copied().unwrap_or(0);
        let mut schema = Schema { types, root: root_index };
        schema.compute_sizes()?;
        Ok(schema)
    }

    /// Reject cycles and over-deep nesting; fill in each type's smallest encoding.
    fn compute_sizes(&mut self) -> Result<(), SchemaError> {
        #[derive(Clone, Copy, PartialEq)]
        enum State {
            New,
            Visiting,
            Done { size: u64, depth: usize },
        }
        fn too_deep(t: &MessageType) -> SchemaError {
            SchemaError::new(&t.name, t.line, format!("types nest more than {MAX_NESTING} deep"))
        }
        // `depth` is how deep this walk already is, so the recursion stops at the limit.
        fn visit(
            types: &[MessageType],
            state: &mut [State],
            i: usize,
            depth: usize,
        ) -> Result<(u64, usize), SchemaError> {
            if let State::Done { size, depth } = state[i] {
                return Ok((size, depth));
            }
            if depth > MAX_NESTING {
                return Err(too_deep(&types[i]));
            }
            state[i] = State::Visiting;
            let (mut size, mut below) = (0u64, 0usize);
            for f in &types[i].fields {
                let elem = match f.ty.base {
                    BaseType::Primitive(p) => p.min_size(),
                    BaseType::Message(j) => {
                        if state[j] == State::Visiting {
                            return Err(SchemaError::new(
                                &types[i].name,
                                f.line,
                                format!("field `{}` makes `{}` contain itself", f.name, types[j].name),
                            ));
                        }
                        let (s, d) = visit(types, state, j, depth + 1)?;
                        below = below.max(d);
                        s
                    }
                };
                size = size.saturating_add(match f.ty.array {
                    ArrayKind::Single => elem,
                    ArrayKind::Fixed(n) => elem.saturating_mul(n as u64),
                    ArrayKind::Unbounded | ArrayKind::Bounded(_) => 4,
                });
            }
            // An empty message still has one byte on the wire (see `Reader::message`).
            let (size, depth_here) = (size.max(1), below + 1);
            if depth_here > MAX_NESTING {
                return Err(too_deep(&types[i]));
            }
            state[i] = State::Done { size, depth: depth_here };
            Ok((size, depth_here))
        }
        let mut state = vec![State::New; self.types.len()];
        for i in 0..self.types.len() {
            visit(&self.types, &mut state, i, 1)?;
        }
        for (t, s) in self.types.iter_mut().zip(&state) {
            if let State::Done { size, .. } = s {
                t.min_size = *size;
            }
        }
        Ok(())
    }

    /// The type the schema is for.
    pub fn root(&self) -> &MessageType {
        &self.types[self.root]
    }

    pub fn root_index(&self) -> usize {
        self.root
    }

    /// Every type: the root and all it uses (in the order they were defined).
    pub fn types(&self) -> &[MessageType] {
        &self.types
    }

    /// A type by any spelling of its name (`pkg/msg/Name`, `pkg/Name`).
    pub fn get(&self, name: &str) -> Option<&MessageType> {
        let n = canonical_name(name, None).ok()?;
        self.types.iter().find(|t| t.name == n)
    }

    /// Decode a message that starts with its 4-byte encapsulation header (as MCAP and
    /// rosbag2 store it). Up to 7 trailing zero bytes (end padding) are accepted.
    pub fn decode(&self, buf: &[u8]) -> Result<Value, CdrError> {
        let root = self.root().short_name();
        if buf.len() < 4 {
            return Err(CdrError::new(CdrErrorKind::Truncated { needed: 4, remaining: buf.len() }, 0).in_field(root));
        }
        let found = [buf[0], buf[1], buf[2], buf[3]];
        let big_endian = match [found[0], found[1]] {
            [0x00, 0x01] => false,
            [0x00, 0x00] => true,
            _ => return Err(CdrError::new(CdrErrorKind::BadHeader { found }, 0).in_field(root)),
        };
        let mut r = Reader { buf, pos: 4, origin: 4, big_endian };
        let v = r.message(self, self.root).map_err(|e| e.in_field(root))?;
        r.finish().map_err(|e| e.in_field(root))?;
        Ok(v)
    }

    /// Decode a body without the encapsulation header (what DDS hands a reader).
    pub fn decode_body(&self, body: &[u8], big_endian: bool) -> Result<Value, CdrError> {
        let root = self.root().short_name();
        let mut r = Reader { buf: body, pos: 0, origin: 0, big_endian };
        let v = r.message(self, self.root).map_err(|e| e.in_field(root))?;
        r.finish().map_err(|e| e.in_field(root))?;
        Ok(v)
    }

    fn element_min_size(&self, ty: &FieldType) -> u64 {
        match ty.base {
            BaseType::Primitive(p) => p.min_size(),
            BaseType::Message(i) => self.types[i].min_size,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Decoding
// ---------------------------------------------------------------------------------------

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Where alignment is measured from (the byte after the encapsulation header).
    origin: usize,
    big_endian: bool,
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn error(&self, kind: CdrErrorKind) -> CdrError {
        CdrError::new(kind, self.pos)
    }

    fn align(&mut self, n: usize) -> Result<(), CdrError> {
        let pad = (n - (self.pos - self.origin) % n) % n;
        if pad > self.remaining() {
            return Err(self.error(CdrErrorKind::Truncated { needed: pad, remaining: self.remaining() }));
        }
        self.pos += pad;
        Ok(())
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        if n > self.remaining() {
            return Err(self.error(CdrErrorKind::Truncated { needed: n, remaining: self.remaining() }));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    /// `N` bytes aligned to `N`, in little-endian order whatever the buffer's.
    fn number<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        self.align(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        if self.big_endian {
            a.reverse();
        }
        Ok(a)
    }

    fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.number()?))
    }

    fn message(&mut self, schema: &Schema, index: usize) -> Result<Value, CdrError> {
        let t = &schema.types[index];
        if t.fields.is_empty() {
            // rosidl gives an empty message one `uint8 structure_needs_at_least_one_member`
            // so that it has a wire form; it carries nothing.
            self.take(1)?;
            return Ok(Value::Struct(Vec::new()));
        }
        let mut out = Vec::with_capacity(t.fields.len());
        for f in &t.fields {
            let v = self.field(schema, &f.ty).map_err(|e| e.in_field(f.name.as_str()))?;
            out.push((f.name.clone(), v));
        }
        Ok(Value::Struct(out))
    }

    fn field(&mut self, schema: &Schema, ty: &FieldType) -> Result<Value, CdrError> {
        match ty.array {
            ArrayKind::Single => self.single(schema, ty),
            ArrayKind::Fixed(n) => self.elements(schema, ty, n),
            ArrayKind::Unbounded | ArrayKind::Bounded(_) => {
                self.align(4)?;
                let at = self.pos;
                let count = self.u32()? as usize;
                if let ArrayKind::Bounded(bound) = ty.array {
                    if count > bound {
                        return Err(CdrError::new(
                            CdrErrorKind::Invalid(format!("sequence of {count} elements exceeds its bound of {bound}")),
                            at,
                        ));
                    }
                }
                self.elements(schema, ty, count)
            }
        }
    }

    fn elements(&mut self, schema: &Schema, ty: &FieldType, n: usize) -> Result<Value, CdrError> {
        let remaining = self.remaining();
        if (n as u64).saturating_mul(schema.element_min_size(ty)) > remaining as u64 {
            let count = u32::try_from(n).unwrap_or(u32::MAX);
            return Err(self.error(CdrErrorKind::SequenceTooLong { count, remaining }));
        }
        if let BaseType::Primitive(p) = ty.base {
            if p.is_byte() {
                return Ok(Value::Bytes(self.take(n)?.to_vec()));
            }
        }
        let mut items = Vec::with_capacity(n);
        for i in 0..n {
            items.push(self.single(schema, ty).map_err(|e| e.in_field(format!("[{i}]")))?);
        }
        Ok(Value::Array(items))
    }

    fn single(&mut self, schema: &Schema, ty: &FieldType) -> Result<Value, CdrError> {
        match ty.base {
            BaseType::Message(i) => self.message(schema, i),
            BaseType::Primitive(p) => self.primitive(p, ty.string_bound),
        }
    }

    fn primitive(&mut self, p: Primitive, string_bound: Option<usize>) -> Result<Value, CdrError> {
        Ok(match p {
            Primitive::Bool => {
                let at = self.pos;
                match self.take(1)?[0] {
                    0 => Value::Bool(false),
                    1 => Value::Bool(true),
                    value => return Err(CdrError::new(CdrErrorKind::InvalidBool { value }, at)),
                }
            }
            Primitive::Byte | Primitive::Char | Primitive::Uint8 => Value::U64(self.take(1)?[0].into()),
            Primitive::Int8 => Value::I64(i8::from_le_bytes(self.number()?).into()),
            Primitive::Int16 => Value::I64(i16::from_le_bytes(self.number()?).into()),
            Primitive::Uint16 => Value::U64(u16::from_le_bytes(self.number()?).into()),
            Primitive::Int32 => Value::I64(i32::from_le_bytes(self.number()?).into()),
            Primitive::Uint32 => Value::U64(u32::from_le_bytes(self.number()?).into()),
            Primitive::Int64 => Value::I64(i64::from_le_bytes(self.number()?)),
            Primitive::Uint64 => Value::U64(u64::from_le_bytes(self.number()?)),
            Primitive::Float32 => Value::F64(f32::from_le_bytes(self.number()?).into()),
            Primitive::Float64 => Value::F64(f64::from_le_bytes(self.number()?)),
            Primitive::String => self.string(string_bound)?,
            Primitive::WString => self.wstring(string_bound)?,
        })
    }

    fn string(&mut self, bound: Option<usize>) -> Result<Value, CdrError> {
        self.align(4)?;
        let start = self.pos;
        let len = self.u32()? as usize;
        if len == 0 {
            return Err(CdrError::new(CdrErrorKind::StringWithoutNul, start));
        }
        let bytes = self.take(len)?;
        if bytes[len - 1] != 0 {
            return Err(CdrError::new(CdrErrorKind::StringNotTerminated, start));
        }
        if let Some(b) = bound {
            if len - 1 > b {
                return Err(CdrError::new(
                    CdrErrorKind::Invalid(format!("string of {} bytes exceeds its bound of {b}", len - 1)),
                    start,
                ));
            }
        }
        std::str::from_utf8(&bytes[..len - 1])
            .map(|s| Value::String(s.to_owned()))
            .map_err(|_| CdrError::new(CdrErrorKind::InvalidUtf8, start))
    }

    /// A `u32` count of UTF-16 code units, then the units, no terminator (rmw_cyclonedds
    /// and Fast CDR 2; Fast CDR 1 wrote 4-byte units, which this does not read).
    fn wstring(&mut self, bound: Option<usize>) -> Result<Value, CdrError> {
        self.align(4)?;
        let start = self.pos;
        let count = self.u32()? as usize;
        let remaining = self.remaining();
        if count.saturating_mul(2) > remaining {
            return Err(self.error(CdrErrorKind::Truncated { needed: count.saturating_mul(2), remaining }));
        }
        if let Some(b) = bound {
            if count > b {
                return Err(CdrError::new(
                    CdrErrorKind::Invalid(format!("wstring of {count} characters exceeds its bound of {b}")),
                    start,
                ));
            }
        }
        let mut units = Vec::with_capacity(count);
        for _ in 0..count {
            units.push(u16::from_le_bytes(self.number()?));
        }
        String::from_utf16(&units)
            .map(Value::String)
            .map_err(|_| CdrError::new(CdrErrorKind::Invalid("wstring is not valid UTF-16".into()), start))
    }

    /// Whatever follows the message must be end padding: fewer than 8 zero bytes.
    fn finish(&self) -> Result<(), CdrError> {
        let rest = &self.buf[self.pos..];
        if rest.len() >= 8 || rest.iter().any(|&b| b != 0) {
            return Err(self.error(CdrErrorKind::TrailingBytes { count: rest.len() }));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cdr::{Cdr, CdrWriter};
    use crate::registry;

    fn parse(name: &str, text: &str) -> Schema {
        Schema::parse(name, text).unwrap_or_else(|e| panic!("{e}"))
    }

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex")).collect()
    }

    /// The value rendered as `#[derive(Debug)]` renders the typed message, so that the two
    /// decoders can be compared field for field on every registered type.
    fn debug_like(schema: &Schema, index: usize, v: &Value) -> String {
        let mut out = String::new();
        render_message(schema, index, v, &mut out);
        out
    }

    fn render_message(schema: &Schema, index: usize, v: &Value, out: &mut String) {
        let t = &schema.types()[index];
        let Value::Struct(fields) = v else { panic!("{} is not a struct: {v:?}", t.name) };
        out.push_str(t.short_name());
        if fields.is_empty() {
            return;
        }
        out.push_str(" { ");
        for (k, ((name, val), f)) in fields.iter().zip(&t.fields).enumerate() {
            if k > 0 {
                out.push_str(", ");
            }
            // The one field whose Rust name differs from its `.msg` name (a keyword).
            let rust = if t.name == "visualization_msgs/Marker" && name == "type" { "marker_type" } else { name };
            out.push_str(rust);
            out.push_str(": ");
            match (f.ty.array, val) {
                (ArrayKind::Single, _) => render_single(schema, &f.ty, val, out),
                (_, Value::Bytes(b)) => out.push_str(&format!("{b:?}")),
                (_, Value::Array(items)) => {
                    out.push('[');
                    for (i, item) in items.iter().enumerate() {
                        if i > 0 {
                            out.push_str(", ");
                        }
                        render_single(schema, &f.ty, item, out);
                    }
                    out.push(']');
                }
                _ => panic!("{}.{name}: array field holds {val:?}", t.name),
            }
        }
        out.push_str(" }");
    }

    fn render_single(schema: &Schema, ty: &FieldType, v: &Value, out: &mut String) {
        let s = match (ty.base, v) {
            (BaseType::Message(i), _) => return render_message(schema, i, v, out),
            (BaseType::Primitive(Primitive::Float32), Value::F64(f)) => format!("{:?}", *f as f32),
            (_, Value::F64(f)) => format!("{f:?}"),
            (_, Value::String(s)) => format!("{s:?}"),
            (_, Value::Bool(b)) => b.to_string(),
            (_, Value::I64(i)) => i.to_string(),
            (_, Value::U64(u)) => u.to_string(),
            _ => panic!("unexpected {v:?} for {ty:?}"),
        };
        out.push_str(&s);
    }

    #[cfg(feature = "random")]
    #[test]
    fn every_registered_type_decodes_as_its_typed_decoder_does() {
        for e in registry::all() {
            let d = e.descriptor;
            let schema = parse(&d.ros_name(), &d.schema_text());
            assert_eq!(schema.root().name, d.short_name());
            for seed in 0..24 {
                let cdr = (e.random_cdr)(&mut crate::random::rng(seed));
                let v = schema.decode(&cdr).unwrap_or_else(|err| panic!("{} seed {seed}: {err}", d.name));
                let typed = (e.debug)(&cdr).unwrap_or_else(|err| panic!("{err}"));
                assert_eq!(debug_like(&schema, schema.root_index(), &v), typed, "{} seed {seed}", d.name);
            }
        }
    }

    #[cfg(feature = "random")]
    #[test]
    fn every_truncation_of_every_registered_type_is_an_error() {
        for e in registry::all() {
            let d = e.descriptor;
            let schema = parse(&d.ros_name(), &d.schema_text());
            for seed in 0..4 {
                let cdr = (e.random_cdr)(&mut crate::random::rng(seed));
                for cut in 0..cdr.len() {
                    let err = schema.decode(&cdr[..cut]).expect_err("a truncated message decoded");
                    assert!(err.offset <= cut, "{} cut {cut}: {err}", d.name);
                    assert!(err.to_string().contains(d.name), "{err}");
                }
            }
        }
    }

    #[cfg(feature = "random")]
    #[test]
    fn corrupted_messages_never_panic() {
        for e in registry::all() {
            let d = e.descriptor;
            let schema = parse(&d.ros_name(), &d.schema_text());
            for seed in 0..2 {
                let cdr = (e.random_cdr)(&mut crate::random::rng(seed));
                for i in 0..cdr.len() {
                    for b in [0x00, 0x02, 0x7f, 0x80, 0xff] {
                        let mut bad = cdr.clone();
                        bad[i] = b;
                        let _ = schema.decode(&bad);
                    }
                }
                // Every aligned word as a huge count: rejected before anything is allocated.
                for i in (4..cdr.len().saturating_sub(3)).step_by(4) {
                    let mut bad = cdr.clone();
                    bad[i..i + 4].copy_from_slice(&[0xff, 0xff, 0xff, 0xff]);
                    let _ = schema.decode(&bad);
                }
            }
        }
    }

    #[test]
    fn point_cloud_fields_match_the_typed_message() {
        let mut cloud = crate::PointCloud2::default();
        cloud.header.stamp = crate::Time { sec: -3, nanosec: 999 };
        cloud.header.frame_id = "map".into();
        cloud.height = 1;
        cloud.width = 2;
        cloud.fields = vec![
            crate::PointField::new("x", 0, crate::PointField::FLOAT32, 1),
            crate::PointField::new("label", 4, crate::PointField::UINT8, 1),
        ];
        cloud.point_step = 5;
        cloud.row_step = 10;
        cloud.data = (0..10).collect();
        cloud.is_dense = true;
        let d = <crate::PointCloud2 as RosMessage>::DESCRIPTOR;
        let v = parse(&d.ros_name(), &d.schema_text()).decode(&cloud.to_cdr()).expect("decode");
        assert_eq!(v.at("header.stamp.sec").and_then(Value::as_i64), Some(-3));
        assert_eq!(v.at("header.stamp.nanosec").and_then(Value::as_u64), Some(999));
        assert_eq!(v.at("header.frame_id").and_then(Value::as_str), Some("map"));
        assert_eq!(v.at("fields[1].name").and_then(Value::as_str), Some("label"));
        assert_eq!(v.at("fields[1].datatype").and_then(Value::as_u64), Some(2));
        assert_eq!(v.at("is_bigendian").and_then(Value::as_bool), Some(false));
        assert_eq!(v.at("data").and_then(Value::as_bytes), Some(&cloud.data[..]));
        assert_eq!(v.at("is_dense").and_then(Value::as_bool), Some(true));
        assert_eq!(v.to_json()["data"], serde_json::json!([0, 1, 2, 3, 4, 5, 6, 7, 8, 9]));
    }

    const EVERYTHING: &str = r#"# Every feature of the format.
int32 ANSWER = 42   # a constant, spaces around `=`
string GREETING="hi # not a comment"
float64 RATIO=-0.5
bool flag true
byte b
char c
int8 i8 -5
uint8 u8 0x10
int16 i16
uint16 u16
int32 i32
uint32 u32
int64 i64
uint64 u64 18446744073709551615
float32 f32 1.5
float64 f64
string s "quoted # \"x\""   # comment after a quoted default
string<=5 bounded
wstring ws
Header header
time t
duration d
uint8[] blob
uint8[3] fixed_blob [1, 2, 255]
float64[] seq [1, 2.5]
int16[<=3] bounded_seq
string<=4[2] names ["ab", 'c,d']
Inner[] inners
test_pkg/msg/Inner one
Empty nothing
float64 after_empty
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: test_pkg/Inner
uint8 a
float64 b
================================================================================
MSG: test_pkg/msg/Empty
# nothing but a comment
"#;

    fn everything_cdr() -> Vec<u8> {
        let mut w = CdrWriter::with_header(256);
        true.encode(&mut w);
        7u8.encode(&mut w); // byte
        b'z'.encode(&mut w); // char
        (-5i8).encode(&mut w);
        200u8.encode(&mut w);
        (-300i16).encode(&mut w);
        60000u16.encode(&mut w);
        (-70000i32).encode(&mut w);
        4_000_000_000u32.encode(&mut w);
        i64::MIN.encode(&mut w);
        u64::MAX.encode(&mut w);
        1.5f32.encode(&mut w);
        f64::NAN.encode(&mut w);
        "q".to_string().encode(&mut w);
        "five!".to_string().encode(&mut w);
        // wstring "hé": two UTF-16 units, no terminator.
        w.write_u32(2);
        (b'h' as u16).encode(&mut w);
        0xe9u16.encode(&mut w);
        // header
        12i32.encode(&mut w);
        34u32.encode(&mut w);
        "base_link".to_string().encode(&mut w);
        // time, duration
        1i32.encode(&mut w);
        2u32.encode(&mut w);
        (-1i32).encode(&mut w);
        3u32.encode(&mut w);
        w.write_byte_seq(&[9, 8, 7]);
        w.write_raw(&[4, 5, 6]);
        vec![0.25f64, -0.0].encode(&mut w);
        vec![1i16, 2, 3].encode(&mut w);
        "ab".to_string().encode(&mut w);
        "cd".to_string().encode(&mut w);
        // inners: two (uint8, float64)
        w.write_u32(2);
        for (a, b) in [(1u8, 1.0f64), (2, 2.0)] {
            a.encode(&mut w);
            b.encode(&mut w);
        }
        3u8.encode(&mut w);
        f64::INFINITY.encode(&mut w);
        // Empty: its one placeholder byte
        0u8.encode(&mut w);
        (-2.0f64).encode(&mut w);
        w.into_inner()
    }

    #[test]
    fn parses_every_feature_of_the_format() {
        let s = parse("test_pkg/msg/Everything", EVERYTHING);
        let root = s.root();
        assert_eq!(root.name, "test_pkg/Everything");
        let names: Vec<&str> = s.types().iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "test_pkg/Everything",
                "std_msgs/Header",
                "test_pkg/Inner",
                "test_pkg/Empty",
                "builtin_interfaces/Time",
                "builtin_interfaces/Duration"
            ]
        );
        assert_eq!(root.constants.len(), 3);
        assert_eq!(root.constant("ANSWER").map(|c| (&c.value, c.line)), Some((&Value::I64(42), 2)));
        assert_eq!(root.constant("GREETING").map(|c| &c.value), Some(&Value::String("hi # not a comment".into())));
        assert_eq!(root.constant("RATIO").map(|c| &c.value), Some(&Value::F64(-0.5)));
        assert_eq!(root.fields.len(), 28);
        let f = |n: &str| root.field(n).unwrap_or_else(|| panic!("no field {n}"));
        assert_eq!(f("flag").default, Some(Value::Bool(true)));
        assert_eq!(f("flag").line, 5);
        assert_eq!(f("i8").default, Some(Value::I64(-5)));
        assert_eq!(f("u8").default, Some(Value::U64(16)));
        assert_eq!(f("u64").default, Some(Value::U64(u64::MAX)));
        assert_eq!(f("f32").default, Some(Value::F64(1.5)));
        assert_eq!(f("s").default, Some(Value::String("quoted # \"x\"".into())));
        assert_eq!(f("bounded").ty.string_bound, Some(5));
        assert_eq!(f("ws").ty.base, BaseType::Primitive(Primitive::WString));
        assert_eq!(f("fixed_blob").ty.array, ArrayKind::Fixed(3));
        assert_eq!(f("fixed_blob").default, Some(Value::Bytes(vec![1, 2, 255])));
        assert_eq!(f("seq").default, Some(Value::Array(vec![Value::F64(1.0), Value::F64(2.5)])));
        assert_eq!(f("bounded_seq").ty.array, ArrayKind::Bounded(3));
        assert_eq!(
            f("names").ty,
            FieldType {
                base: BaseType::Primitive(Primitive::String),
                string_bound: Some(4),
                array: ArrayKind::Fixed(2)
            }
        );
        assert_eq!(
            f("names").default,
            Some(Value::Array(vec![Value::String("ab".into()), Value::String("c,d".into())]))
        );
        // `Inner` and `test_pkg/msg/Inner` are one type; `Header`, `time`, `duration` resolve.
        assert_eq!(f("inners").ty.base, f("one").ty.base);
        let name_of = |field: &str| match f(field).ty.base {
            BaseType::Message(i) => s.types()[i].name.clone(),
            BaseType::Primitive(p) => p.name().into(),
        };
        assert_eq!(name_of("header"), "std_msgs/Header");
        assert_eq!(name_of("t"), "builtin_interfaces/Time");
        assert_eq!(name_of("d"), "builtin_interfaces/Duration");
        assert_eq!(name_of("nothing"), "test_pkg/Empty");
        assert!(s.get("test_pkg/msg/Empty").is_some_and(|t| t.fields.is_empty()));
    }

    #[test]
    fn decodes_every_feature_of_the_format() {
        let s = parse("test_pkg/msg/Everything", EVERYTHING);
        let v = s.decode(&everything_cdr()).unwrap_or_else(|e| panic!("{e}"));
        let at = |p: &str| v.at(p).unwrap_or_else(|| panic!("no {p} in {v:?}")).clone();
        assert_eq!(at("flag"), Value::Bool(true));
        assert_eq!(at("b"), Value::U64(7));
        assert_eq!(at("c"), Value::U64(u64::from(b'z')));
        assert_eq!(at("i8"), Value::I64(-5));
        assert_eq!(at("u8"), Value::U64(200));
        assert_eq!(at("i16"), Value::I64(-300));
        assert_eq!(at("u16"), Value::U64(60000));
        assert_eq!(at("i32"), Value::I64(-70000));
        assert_eq!(at("u32"), Value::U64(4_000_000_000));
        assert_eq!(at("i64"), Value::I64(i64::MIN));
        assert_eq!(at("u64"), Value::U64(u64::MAX));
        assert_eq!(at("f32"), Value::F64(1.5));
        assert!(at("f64").as_f64().is_some_and(f64::is_nan));
        assert_eq!(at("s"), Value::String("q".into()));
        assert_eq!(at("bounded"), Value::String("five!".into()));
        assert_eq!(at("ws"), Value::String("hé".into()));
        assert_eq!(at("header.stamp.sec"), Value::I64(12));
        assert_eq!(at("header.frame_id"), Value::String("base_link".into()));
        assert_eq!(at("t.nanosec"), Value::U64(2));
        assert_eq!(at("d.sec"), Value::I64(-1));
        assert_eq!(at("blob"), Value::Bytes(vec![9, 8, 7]));
        assert_eq!(at("fixed_blob"), Value::Bytes(vec![4, 5, 6]));
        assert_eq!(at("seq"), Value::Array(vec![Value::F64(0.25), Value::F64(-0.0)]));
        assert_eq!(at("bounded_seq[2]"), Value::I64(3));
        assert_eq!(at("names[1]"), Value::String("cd".into()));
        assert_eq!(at("inners[1].b"), Value::F64(2.0));
        assert_eq!(at("one.a"), Value::U64(3));
        assert_eq!(at("nothing"), Value::Struct(Vec::new()));
        assert_eq!(at("after_empty"), Value::F64(-2.0));
        let j = v.to_json();
        assert_eq!(j["f64"], "NaN");
        assert_eq!(j["one"]["b"], "Infinity");
        assert_eq!(j["u64"], serde_json::json!(u64::MAX));
        assert_eq!(j["i64"], serde_json::json!(i64::MIN));
        assert_eq!(j["blob"], serde_json::json!([9, 8, 7]));
        assert_eq!(j["nothing"], serde_json::json!({}));
        assert_eq!(j["inners"][0], serde_json::json!({"a": 1, "b": 1.0}));
    }

    #[test]
    fn big_endian_decodes_to_the_same_values() {
        let s = parse("p/T", "uint8 a\nfloat64 b\nstring s\nint16[] v\nuint32 w\n");
        let mut le = CdrWriter::with_header(64);
        7u8.encode(&mut le);
        1.5f64.encode(&mut le);
        "hi".to_string().encode(&mut le);
        vec![1i16, -2].encode(&mut le);
        0xdead_beefu32.encode(&mut le);
        let mut be = vec![0, 0, 0, 0, 7, 0, 0, 0, 0, 0, 0, 0];
        be.extend_from_slice(&1.5f64.to_be_bytes());
        be.extend_from_slice(&[0, 0, 0, 3, b'h', b'i', 0, 0]);
        be.extend_from_slice(&[0, 0, 0, 2, 0, 1, 0xff, 0xfe]);
        be.extend_from_slice(&0xdead_beefu32.to_be_bytes());
        let a = s.decode(&le.into_inner()).expect("LE");
        assert_eq!(s.decode(&be).expect("BE"), a);
        assert_eq!(a.at("v[1]"), Some(&Value::I64(-2)));
        assert_eq!(s.decode_body(&be[4..], true).expect("BE body"), a);
    }

    /// A real `/add_two_ints/_service_event` message from rosbag2's `only_services.mcap`,
    /// whose schema is the bare `.srv` text.
    #[test]
    fn service_event_from_srv_text() {
        let s = parse("example_interfaces/srv/AddTwoInts_Event", "int64 a\nint64 b\n---\nint64 sum\n");
        assert_eq!(s.root().name, "example_interfaces/AddTwoInts_Event");
        assert!(s.get("example_interfaces/srv/AddTwoInts_Request").is_some());
        assert!(s.get("service_msgs/msg/ServiceEventInfo").is_some_and(|t| t.constant("RESPONSE_SENT").is_some()));
        let msg = hex(concat!(
            "00010000010000002121",
            "2e65beda462b010feb7d6c2aa9d2000000000000130400000000010000000000000001000000",
            "000000000100000000000000030000000000000000000000"
        ));
        let v = s.decode(&msg).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(v.at("info.event_type"), Some(&Value::U64(1)));
        assert_eq!(v.at("info.stamp.sec"), Some(&Value::I64(0x652e_2121)));
        assert_eq!(v.at("info.client_gid").and_then(Value::as_array).map(<[Value]>::len), Some(16));
        assert_eq!(v.at("info.sequence_number"), Some(&Value::I64(1)));
        assert_eq!(v.at("request[0].a"), Some(&Value::I64(1)));
        assert_eq!(v.at("request[0].b"), Some(&Value::I64(3)));
        assert_eq!(v.at("response"), Some(&Value::Array(Vec::new())));
    }

    #[test]
    fn builtin_sub_types_may_be_left_out() {
        let s = parse("p/msg/T", "builtin_interfaces/Time stamp\nbuiltin_interfaces/msg/Duration d\n");
        assert_eq!(s.types().len(), 3);
        let mut w = CdrWriter::with_header(16);
        for x in [1i32, 2, 3, 4] {
            x.encode(&mut w);
        }
        let v = s.decode(&w.into_inner()).expect("decode");
        assert_eq!(v.at("d.nanosec"), Some(&Value::U64(4)));
    }

    #[test]
    fn a_type_repeated_identically_is_accepted() {
        // rosbag2's talker.mcap writes a dependency once per use.
        let sep = "=".repeat(80);
        let text =
            format!("Inner a\nInner b\n{sep}\nMSG: p/Inner\n# one\nint32 x\n{sep}\nMSG: p/Inner\n# two\nint32 x\n");
        assert_eq!(parse("p/T", &text).types().len(), 2);
        let text = format!("Inner a\n{sep}\nMSG: p/Inner\nint32 x\n{sep}\nMSG: p/Inner\nint64 x\n");
        let e = Schema::parse("p/T", &text).expect_err("conflicting definitions");
        assert_eq!((e.type_name.as_str(), e.line), ("p/Inner", 6), "{e}");
    }

    fn schema_error(name: &str, text: &str) -> SchemaError {
        match Schema::parse(name, text) {
            Ok(s) => panic!("{text:?} parsed: {s:?}"),
            Err(e) => e,
        }
    }

    #[test]
    fn schema_errors_name_the_type_and_line() {
        let sep = "=".repeat(80);
        let cases: Vec<(String, &str, usize, &str)> = vec![
            ("int32 x\nFoo y\n".into(), "p/T", 2, "`p/Foo`"),
            ("int32 x\n\nint32[0] y\n".into(), "p/T", 3, "array size"),
            ("int32[] FOO=1\n".into(), "p/T", 1, "cannot be an array"),
            ("uint8 x 300\n".into(), "p/T", 1, "out of range"),
            ("int8[2] x [1, 2, 3]\n".into(), "p/T", 1, "3 values"),
            ("bool x maybe\n".into(), "p/T", 1, "not a bool"),
            ("string<=2 x \"abc\"\n".into(), "p/T", 1, "bound"),
            ("int32 x\nint32 x\n".into(), "p/T", 2, "twice"),
            ("justonetoken\n".into(), "p/T", 1, "expected `type name`"),
            ("int32 9x\n".into(), "p/T", 1, "name"),
            ("int32 x-y\n".into(), "p/T", 1, "unexpected"),
            ("a/b/c/d x\n".into(), "p/T", 1, "not a type name"),
            ("int32[3 x\n".into(), "p/T", 1, "ends with `]`"),
            (format!("Inner i\n{sep}\nMSG: p/Inner\nInner again\n"), "p/Inner", 4, "contain itself"),
            (format!("A a\n{sep}\nMSG: p/A\nB b\n{sep}\nMSG: p/B\nA a\n"), "p/B", 7, "contain itself"),
            (format!("int32 x\n{sep}\nint32 y\n"), "p/T", 3, "MSG:"),
            (format!("int32 x\n{sep}\n"), "p/T", 2, "separator"),
            ("Inner x 1\n".into(), "p/T", 1, "default"),
            ("int32 a\n---\nint32 b\n---\nint32 c\n".into(), "p/T", 4, "action"),
            ("int32 a\n---\nint32 b\n".into(), "p/T", 2, "service"),
        ];
        for (text, ty, line, needle) in cases {
            let e = schema_error("p/msg/T", &text);
            assert_eq!((e.type_name.as_str(), e.line), (ty, line), "{text:?}: {e}");
            assert!(e.to_string().contains(needle), "{text:?}: {e}");
        }
        assert!(schema_error("NoPackage", "").to_string().contains("no package"));
        // A chain nested deeper than the limit.
        let mut text = String::from("T1 t\n");
        for i in 1..=MAX_NESTING + 1 {
            text.push_str(&format!("{sep}\nMSG: p/T{i}\nT{} t\n", i + 1));
        }
        text.push_str(&format!("{sep}\nMSG: p/T{}\nint32 x\n", MAX_NESTING + 2));
        assert!(schema_error("p/T0", &text).message.contains("nest"));
    }

    fn decode_error(schema: &Schema, buf: &[u8]) -> CdrError {
        match schema.decode(buf) {
            Ok(v) => panic!("{buf:02x?} decoded: {v:?}"),
            Err(e) => e,
        }
    }

    #[test]
    fn decode_errors_name_the_field_and_offset() {
        let s = parse("p/T", "uint8 a\nint16[<=2] v\nInner[] inner\n===\nMSG: p/Inner\nbool ok\nstring<=3 name\n");
        let good = [0, 1, 0, 0, 9, 0, 0, 0, 1, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0];
        assert!(s.decode(&good).is_ok());
        // Up to 7 zero bytes of end padding are fine; more, or anything not zero, is not.
        assert!(s.decode(&[&good[..], &[0; 7]].concat()).is_ok());
        let e = decode_error(&s, &[&good[..], &[0; 8]].concat());
        assert!(matches!(e.kind, CdrErrorKind::TrailingBytes { count: 8 }), "{e}");
        let e = decode_error(&s, &[&good[..], &[1]].concat());
        assert!(matches!(e.kind, CdrErrorKind::TrailingBytes { count: 1 }), "{e}");

        let e = decode_error(&s, &[0, 1, 0, 0, 9, 0, 0, 0, 3, 0, 0, 0, 1, 0, 2, 0, 3, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!((e.path_string().as_str(), e.offset), ("T.v", 8), "{e}");
        assert!(e.to_string().contains("bound of 2"), "{e}");

        let e = decode_error(&s, &[0, 1, 0, 0, 9, 0, 0, 0, 0, 0, 0, 0, 0xff, 0xff, 0xff, 0xff, 1]);
        assert!(matches!(e.kind, CdrErrorKind::SequenceTooLong { count: u32::MAX, remaining: 1 }), "{e}");
        assert_eq!(e.path_string(), "T.inner");

        let bad_bool = [0, 1, 0, 0, 9, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 1, 0, 0, 0, 0];
        let e = decode_error(&s, &bad_bool);
        assert_eq!((e.path_string().as_str(), e.offset), ("T.inner[0].ok", 16), "{e}");
        assert!(matches!(e.kind, CdrErrorKind::InvalidBool { value: 2 }), "{e}");

        let long_name =
            [0, 1, 0, 0, 9, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 5, 0, 0, 0, b'a', b'b', b'c', b'd', 0];
        let e = decode_error(&s, &long_name);
        assert_eq!((e.path_string().as_str(), e.offset), ("T.inner[0].name", 20), "{e}");
        assert!(e.to_string().contains("CDR decode error in T.inner[0].name at byte 20"), "{e}");

        for header in [[7u8, 7, 0, 0], [0, 7, 0, 0], [0, 2, 0, 0]] {
            let e = decode_error(&s, &[&header[..], &good[4..]].concat());
            assert!(matches!(e.kind, CdrErrorKind::BadHeader { .. }), "{e}");
        }
        assert!(matches!(decode_error(&s, &[0, 1]).kind, CdrErrorKind::Truncated { .. }));
    }

    #[test]
    fn empty_message_is_its_placeholder_byte() {
        let s = parse("test_msgs/msg/Empty", "");
        assert_eq!(s.decode(&[0, 1, 0, 0, 0]).expect("empty"), Value::Struct(Vec::new()));
        assert!(s.decode(&[0, 1, 0, 0]).is_err());
        assert_eq!(s.root().min_size, 1);
    }
}
