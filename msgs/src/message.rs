//! The message trait: type names (ROS and DDS), `.msg` text and MCAP `ros2msg` schemas.

use crate::cdr::{Cdr, CdrError, CdrReader, CdrWriter};

/// Static description of one message type: where it lives, its own `.msg` text, and the
/// types its fields use (for the concatenated schema text).
#[derive(Debug)]
pub struct MsgDescriptor {
    pub package: &'static str,
    pub name: &'static str,
    /// The `.msg` definition of this type alone (fields and constants).
    pub text: &'static str,
    /// Message types used by fields, direct dependencies only.
    pub deps: &'static [&'static MsgDescriptor],
}

/// The separator line between definitions in a concatenated `ros2msg` schema.
pub const SCHEMA_SEPARATOR: &str = "================================================================================";

impl MsgDescriptor {
    /// `sensor_msgs/msg/PointCloud2`: the name rosbag2 writes in `metadata.yaml` and MCAP
    /// schemas.
    pub fn ros_name(&self) -> String {
        format!("{}/msg/{}", self.package, self.name)
    }

    /// `sensor_msgs/PointCloud2`: the short form used after `MSG:` in schemas.
    pub fn short_name(&self) -> String {
        format!("{}/{}", self.package, self.name)
    }

    /// `sensor_msgs::msg::dds_::PointCloud2_`: the DDS type name ROS 2 registers.
    pub fn dds_name(&self) -> String {
        format!("{}::msg::dds_::{}_", self.package, self.name)
    }

    /// The full `ros2msg` schema: this type's text, then every dependency (depth first,
    /// each once) after a separator line and `MSG: pkg/Name`, as rosbag2 writes it.
    pub fn schema_text(&self) -> String {
        let mut out = self.text.trim_end().to_string();
        out.push('\n');
        let mut seen: Vec<*const MsgDescriptor> = vec![self as *const _];
        let mut stack: Vec<&MsgDescriptor> = self.deps.iter().rev().copied().collect();
        while let Some(d) = stack.pop() {
            if seen.contains(&(d as *const _)) {
                continue;
            }
            seen.push(d as *const _);
            out.push_str(SCHEMA_SEPARATOR);
            out.push('\n');
            out.push_str("MSG: ");
            out.push_str(&d.short_name());
            out.push('\n');
            out.push_str(d.text.trim_end());
            out.push('\n');
            stack.extend(d.deps.iter().rev().copied());
        }
        out
    }
}

/// A ROS 2 message type.
pub trait RosMessage: Cdr + Clone + std::fmt::Debug + Default + PartialEq + Send + Sync + 'static {
    const DESCRIPTOR: &'static MsgDescriptor;

    /// Encode with the encapsulation header.
    fn to_cdr(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_header(self.encoded_size_hint());
        self.encode(&mut w);
        w.into_inner()
    }

    /// Decode a buffer that starts with the encapsulation header; errors name the type.
    fn from_cdr(buf: &[u8]) -> Result<Self, CdrError> {
        crate::cdr::from_slice(buf).map_err(|e| e.in_field(Self::DESCRIPTOR.name))
    }

    /// Decode a body without header (DDS).
    fn from_cdr_body(buf: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::body_only(buf);
        let v = Self::decode(&mut r).map_err(|e| e.in_field(Self::DESCRIPTOR.name))?;
        r.finish().map_err(|e| e.in_field(Self::DESCRIPTOR.name))?;
        Ok(v)
    }

    /// Encode without header (DDS).
    fn to_cdr_body(&self) -> Vec<u8> {
        let mut w = CdrWriter::body_only(self.encoded_size_hint());
        self.encode(&mut w);
        w.into_inner()
    }

    /// A capacity guess so that large payloads are not reallocated while encoding.
    fn encoded_size_hint(&self) -> usize {
        256
    }

    /// Semantic checks beyond the wire format (PointCloud2 layout, for example), run by
    /// subscribers on every received message.
    fn validate_message(&self) -> Result<(), String> {
        Ok(())
    }
}

/// Define a message struct with its CDR codec, descriptor and random generator.
///
/// Fields are encoded in declaration order, exactly as the `.msg` text lists them.
#[macro_export]
macro_rules! ros_message {
    (
        $(#[$meta:meta])*
        $pkg:literal :: $name:ident ;
        deps [$($dep:ty),* $(,)?] ;
        text $text:expr ;
        { $( $(#[$fmeta:meta])* $field:ident : $fty:ty ),* $(,)? }
    ) => {
        $crate::ros_message! { @struct [Default] $(#[$meta])* $pkg :: $name ; { $( $(#[$fmeta])* $field : $fty ),* } }
        impl $crate::message::RosMessage for $name {
            const DESCRIPTOR: &'static $crate::message::MsgDescriptor =
                $crate::ros_message!(@descriptor $pkg :: $name ; [$($dep),*] ; $text);
        }
    };
    // Fields without `Default` (arrays longer than 32): the type implements it by hand.
    (
        $(#[$meta:meta])*
        $pkg:literal :: $name:ident ;
        deps [$($dep:ty),* $(,)?] ;
        text $text:expr ;
        manual_default ;
        { $( $(#[$fmeta:meta])* $field:ident : $fty:ty ),* $(,)? }
    ) => {
        $crate::ros_message! { @struct [] $(#[$meta])* $pkg :: $name ; { $( $(#[$fmeta])* $field : $fty ),* } }
        impl $crate::message::RosMessage for $name {
            const DESCRIPTOR: &'static $crate::message::MsgDescriptor =
                $crate::ros_message!(@descriptor $pkg :: $name ; [$($dep),*] ; $text);
        }
    };
    // The type writes its own `RosMessage` impl (to add validation or a size hint), using
    // `ros_message!(@descriptor ...)` for the descriptor.
    (
        $(#[$meta:meta])*
        $pkg:literal :: $name:ident ;
        manual_impl ;
        { $( $(#[$fmeta:meta])* $field:ident : $fty:ty ),* $(,)? }
    ) => {
        $crate::ros_message! { @struct [Default] $(#[$meta])* $pkg :: $name ; { $( $(#[$fmeta])* $field : $fty ),* } }
    };
    (@descriptor $pkg:literal :: $name:ident ; [$($dep:ty),*] ; $text:expr) => {
        &$crate::message::MsgDescriptor {
            package: $pkg,
            name: stringify!($name),
            text: $text,
            deps: &[$( <$dep as $crate::message::RosMessage>::DESCRIPTOR ),*],
        }
    };
    (
        @struct [$($derive:ident)?]
        $(#[$meta:meta])*
        $pkg:literal :: $name:ident ;
        { $( $(#[$fmeta:meta])* $field:ident : $fty:ty ),* }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, PartialEq $(, $derive)?)]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $fty, )*
        }

        impl $crate::cdr::Cdr for $name {
            const MIN_SIZE: usize = 0 $( + <$fty as $crate::cdr::Cdr>::MIN_SIZE )*;
            #[inline]
            fn encode(&self, w: &mut $crate::cdr::CdrWriter) {
                $( $crate::cdr::Cdr::encode(&self.$field, w); )*
            }
            fn decode(r: &mut $crate::cdr::CdrReader<'_>) -> Result<Self, $crate::cdr::CdrError> {
                Ok(Self {
                    $( $field: <$fty as $crate::cdr::Cdr>::decode(r)
                        .map_err(|e| e.in_field(stringify!($field)))?, )*
                })
            }
        }

        #[cfg(feature = "random")]
        impl $crate::random::Random for $name {
            fn random(rng: &mut $crate::random::Rng) -> Self {
                Self { $( $field: $crate::random::Random::random(rng), )* }
            }
        }
    };
}
