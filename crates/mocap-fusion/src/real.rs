//! The floating-point abstraction the filter is generic over (`f32` and `f64`).
//!
//! With the `std` feature the methods call the standard library; without it they call `libm`.
//! `sqrt` is correctly rounded either way (IEEE 754), which is what the x-io reproduction needs.

use core::fmt::Debug;
use core::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

/// A floating-point scalar: implemented for `f32` and `f64` only.
pub trait Real:
    Copy
    + Debug
    + Default
    + PartialEq
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + Send
    + Sync
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    const HALF: Self;
    const TWO: Self;
    const FOUR: Self;
    const EIGHT: Self;
    /// The Arduino MadgwickAHRS library's radians → degrees factor (`57.29578f`).
    const RAD_TO_DEG_ARDUINO: Self;

    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    fn sin(self) -> Self;
    fn cos(self) -> Self;
    fn atan2(self, other: Self) -> Self;
    fn asin(self) -> Self;
    fn acos(self) -> Self;
    fn ln(self) -> Self;
    fn is_finite(self) -> bool;
    fn is_nan(self) -> bool;
    /// `self` limited to `[lo, hi]`; NaN stays NaN.
    fn clamp_to(self, lo: Self, hi: Self) -> Self {
        if self < lo {
            lo
        } else if self > hi {
            hi
        } else {
            self
        }
    }
}

macro_rules! impl_real {
    ($t:ident, $sqrt:ident, $fabs:ident, $sin:ident, $cos:ident, $atan2:ident, $asin:ident, $acos:ident, $log:ident) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const HALF: Self = 0.5;
            const TWO: Self = 2.0;
            const FOUR: Self = 4.0;
            const EIGHT: Self = 8.0;
            const RAD_TO_DEG_ARDUINO: Self = 57.29578;

            #[inline]
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline]
            fn sqrt(self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::sqrt(self)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$sqrt(self)
                }
            }
            #[inline]
            fn abs(self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::abs(self)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$fabs(self)
                }
            }
            #[inline]
            fn sin(self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::sin(self)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$sin(self)
                }
            }
            #[inline]
            fn cos(self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::cos(self)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$cos(self)
                }
            }
            #[inline]
            fn atan2(self, other: Self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::atan2(self, other)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$atan2(self, other)
                }
            }
            #[inline]
            fn asin(self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::asin(self)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$asin(self)
                }
            }
            #[inline]
            fn acos(self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::acos(self)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$acos(self)
                }
            }
            #[inline]
            fn ln(self) -> Self {
                #[cfg(feature = "std")]
                {
                    $t::ln(self)
                }
                #[cfg(not(feature = "std"))]
                {
                    libm::$log(self)
                }
            }
            #[inline]
            fn is_finite(self) -> bool {
                $t::is_finite(self)
            }
            #[inline]
            fn is_nan(self) -> bool {
                $t::is_nan(self)
            }
        }
    };
}

impl_real!(f32, sqrtf, fabsf, sinf, cosf, atan2f, asinf, acosf, logf);
impl_real!(f64, sqrt, fabs, sin, cos, atan2, asin, acos, log);
