//! The per-field machinery behind [`crate::message!`]: ROS 2 type names, CDR encoding and
//! decoding, and the finite-value check, for every field type a message may hold.

use crate::cdr::{CdrError, CdrReader, CdrWriter};

/// A type that can stand as a field of a message.
pub trait Field: Sized + Copy {
    /// The ROS 2 `.msg` type of this field (`float64`, `float64[3]`, `omav_msgs/Header`).
    fn ros_type() -> String;
    /// Appends the `.msg` definitions of nested message types this field needs, by full name.
    fn ros_deps(_out: &mut Vec<(&'static str, String)>) {}
    fn write(&self, w: &mut CdrWriter<'_>);
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;
    /// True when every floating-point value in it is finite.
    fn is_finite(&self) -> bool;
}

macro_rules! prim {
    ($t:ty, $ros:literal, $w:ident, $finite:expr) => {
        impl Field for $t {
            fn ros_type() -> String {
                $ros.to_string()
            }
            fn write(&self, w: &mut CdrWriter<'_>) {
                w.$w(*self)
            }
            fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
                r.$w()
            }
            fn is_finite(&self) -> bool {
                let f: fn(&$t) -> bool = $finite;
                f(self)
            }
        }
    };
}

prim!(f64, "float64", f64, |v| f64::is_finite(*v));
prim!(u64, "uint64", u64, |_| true);
prim!(i64, "int64", i64, |_| true);
prim!(u32, "uint32", u32, |_| true);
prim!(u8, "uint8", u8, |_| true);

impl<T: Field, const N: usize> Field for [T; N] {
    fn ros_type() -> String {
        format!("{}[{}]", T::ros_type(), N)
    }
    fn ros_deps(out: &mut Vec<(&'static str, String)>) {
        T::ros_deps(out)
    }
    fn write(&self, w: &mut CdrWriter<'_>) {
        for v in self {
            v.write(w)
        }
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        // Fixed-size and Copy: read into a stack array without allocating.
        let first = T::read(r)?;
        let mut out = [first; N];
        for slot in out.iter_mut().skip(1) {
            *slot = T::read(r)?;
        }
        Ok(out)
    }
    fn is_finite(&self) -> bool {
        self.iter().all(Field::is_finite)
    }
}
