//! The register codec of DESIGN.md §5: scaled values to 16-bit registers and back.
//!
//! Unlike the simulator's encoder (which saturates, as a controller showing its own state may),
//! the bridge's encoders **refuse** a value that does not fit: a command is either written exactly
//! (to the nearest unit) or not at all. Nothing wraps and nothing saturates silently.

use thiserror::Error;

/// A value that cannot be written to a register.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum RangeError {
    /// The value is NaN or infinite.
    #[error("{value} is not finite")]
    NotFinite {
        /// The value given (before scaling).
        value: f64,
    },
    /// The value, scaled and rounded, is outside the register's range.
    #[error("{value} × {unit_per} = {scaled} is outside {min}..={max}")]
    OutOfRange {
        /// The value given (before scaling).
        value: f64,
        /// Register units per unit of `value` (e.g. 1e4 for m/s → 0.1 mm/s).
        unit_per: f64,
        /// The scaled, rounded value.
        scaled: f64,
        /// The smallest value the register holds.
        min: i64,
        /// The largest value the register holds.
        max: i64,
    },
}

/// Scale of linear velocities: m/s → 0.1 mm/s (registers 130–132).
pub const LINEAR_VELOCITY_SCALE: f64 = 1e4;
/// Scale of angular velocities: rad/s → 0.1 mrad/s (registers 133–135).
pub const ANGULAR_VELOCITY_SCALE: f64 = 1e4;
/// Scale of the acceleration limit: m/s² → mm/s² (register 136).
pub const ACCELERATION_SCALE: f64 = 1e3;
/// Scale of TCP positions: m → 0.1 mm (registers 400–402).
pub const POSITION_SCALE: f64 = 1e4;
/// Scale of angles (joints, rotation vector): rad → mrad (270–275, 403–405).
pub const ANGLE_SCALE: f64 = 1e3;

fn scaled(value: f64, unit_per: f64, min: i64, max: i64) -> Result<i64, RangeError> {
    if !value.is_finite() {
        return Err(RangeError::NotFinite { value });
    }
    // `round` is half away from zero, as the simulator's encoder.
    let s = (value * unit_per).round();
    // Compared as floats: an infinite or huge product never reaches the cast.
    if !(s >= min as f64 && s <= max as f64) {
        return Err(RangeError::OutOfRange {
            value,
            unit_per,
            scaled: s,
            min,
            max,
        });
    }
    Ok(s as i64)
}

/// Encodes `value · unit_per` as a signed (two's complement) register, rounded to the nearest
/// unit; a result outside `−32768..=32767` or a non-finite value is refused.
pub fn encode_signed(value: f64, unit_per: f64) -> Result<u16, RangeError> {
    let s = scaled(value, unit_per, i64::from(i16::MIN), i64::from(i16::MAX))?;
    // In range by the check above.
    Ok(i16::try_from(s).map_or(0, i16::cast_unsigned))
}

/// Encodes `value · unit_per` as an unsigned register (`0..=65535`), rounded; refuses what does
/// not fit.
pub fn encode_unsigned(value: f64, unit_per: f64) -> Result<u16, RangeError> {
    let s = scaled(value, unit_per, 0, i64::from(u16::MAX))?;
    Ok(u16::try_from(s).unwrap_or(0))
}

/// Decodes a two's complement register (`v > 32767 → v − 65536`).
#[must_use]
pub fn decode_signed(raw: u16) -> i16 {
    raw.cast_signed()
}

/// Register 136: the acceleration limit in mm/s². The follower reads 0 as "its default", so a
/// positive acceleration that rounds to 0 is written as 1 mm/s²; negative or too large values are
/// refused.
pub fn encode_acceleration(acceleration_m_s2: f64) -> Result<u16, RangeError> {
    let raw = encode_unsigned(acceleration_m_s2, ACCELERATION_SCALE)?;
    Ok(raw.max(1))
}

/// Register 138: the command timeout, ms (0 would mean the follower's default of 100 ms, so it
/// is written as given; the caller checks it is positive).
#[must_use]
pub fn encode_timeout_ms(timeout_ms: u16) -> u16 {
    timeout_ms
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn signed_extremes_are_exact_and_never_wrap() {
        assert_eq!(encode_signed(3.2767, 1e4), Ok(0x7FFF));
        assert_eq!(encode_signed(-3.2768, 1e4), Ok(0x8000));
        assert_eq!(decode_signed(0x8000), -32768);
        assert_eq!(decode_signed(0x7FFF), 32767);
        assert_eq!(decode_signed(0xFFFF), -1);
        assert_eq!(encode_signed(-0.0001, 1e4), Ok(0xFFFF));
        assert_eq!(encode_signed(0.0, 1e4), Ok(0));
        assert_eq!(encode_signed(-0.0, 1e4), Ok(0));
        // One unit beyond either end is refused, not wrapped or saturated.
        assert!(matches!(encode_signed(3.2768, 1e4), Err(RangeError::OutOfRange { scaled, .. }) if scaled == 32768.0));
        assert!(matches!(encode_signed(-3.2769, 1e4), Err(RangeError::OutOfRange { scaled, .. }) if scaled == -32769.0));
        // 5 m/s is 50000 in 0.1 mm/s: it would wrap to −15536.
        assert!(encode_signed(5.0, LINEAR_VELOCITY_SCALE).is_err());
        assert!(encode_signed(1e300, 1e4).is_err());
        assert!(encode_signed(f64::NAN, 1e4).is_err());
        assert!(encode_signed(f64::INFINITY, 1.0).is_err());
        assert!(encode_signed(f64::NEG_INFINITY, 1.0).is_err());
        // Rounding: half away from zero, to the nearest unit.
        assert_eq!(encode_signed(0.5, 1.0), Ok(1));
        assert_eq!(encode_signed(-0.5, 1.0), Ok(0xFFFF));
        assert_eq!(encode_signed(0.4999, 1.0), Ok(0));
        assert_eq!(encode_signed(32767.4, 1.0), Ok(32767));
        assert!(encode_signed(32767.5, 1.0).is_err());
        assert_eq!(encode_signed(-32768.4, 1.0), Ok(0x8000));
        assert!(encode_signed(-32768.5, 1.0).is_err());
    }

    #[test]
    fn every_signed_value_round_trips() {
        for v in i16::MIN..=i16::MAX {
            let raw = encode_signed(f64::from(v), 1.0).unwrap();
            assert_eq!(decode_signed(raw), v);
            assert_eq!(raw, v.cast_unsigned());
            // Through the unit: v × 0.1 mm/s.
            let raw = encode_signed(f64::from(v) * 1e-4, 1e4).unwrap();
            assert_eq!(decode_signed(raw), v, "{v}");
        }
    }

    #[test]
    fn every_unsigned_value_round_trips_and_the_ends_are_refused() {
        for v in 0..=u16::MAX {
            assert_eq!(encode_unsigned(f64::from(v), 1.0), Ok(v));
        }
        assert!(encode_unsigned(65535.5, 1.0).is_err());
        assert!(encode_unsigned(-0.6, 1.0).is_err());
        assert_eq!(encode_unsigned(-0.4, 1.0), Ok(0));
        assert!(encode_unsigned(f64::NAN, 1.0).is_err());
    }

    #[test]
    fn acceleration_and_timeout_registers() {
        assert_eq!(encode_acceleration(0.5), Ok(500));
        assert_eq!(encode_acceleration(65.535), Ok(65535));
        assert!(encode_acceleration(65.536).is_err());
        assert_eq!(encode_acceleration(0.0), Ok(1), "0 would be the follower's default");
        assert_eq!(encode_acceleration(0.0001), Ok(1));
        assert!(encode_acceleration(-1.0).is_err());
        assert!(encode_acceleration(f64::NAN).is_err());
        assert_eq!(encode_timeout_ms(100), 100);
        let e = encode_signed(5.0, LINEAR_VELOCITY_SCALE).unwrap_err();
        assert!(e.to_string().contains("50000"), "{e}");
    }
}
