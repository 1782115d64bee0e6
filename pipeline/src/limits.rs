//! Bounds of numbers from the command line (and so from `neft.toml`, whose values
//! are parsed as flags): checked by the flag parser, before anything runs, and
//! stated in each flag's help and error.

/// A whole number in `min..=max`, of any integer type.
fn whole<T>(min: T, max: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
where
    T: std::str::FromStr + PartialOrd + std::fmt::Display + Copy + Send + Sync + 'static,
{
    move |s: &str| {
        let v: T = s
            .trim()
            .parse()
            .map_err(|_| format!("expected a whole number from {min} to {max}, found {s:?}"))?;
        if v < min || v > max {
            return Err(format!("{v} is out of range: from {min} to {max}"));
        }
        Ok(v)
    }
}

/// A whole number in `min..=max`.
pub fn count(
    min: usize,
    max: usize,
) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    whole(min, max)
}

/// A finite number in `(0, max]`.
pub fn positive(max: f64) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("expected a number above 0 and at most {max}, found {s:?}"))?;
        if !(v.is_finite() && v > 0.0 && v <= max) {
            return Err(format!(
                "{s} is out of range: a finite number above 0 and at most {max}"
            ));
        }
        Ok(v)
    }
}

/// A finite number in `[0, max]`.
pub fn non_negative(
    max: f64,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("expected a number from 0 to {max}, found {s:?}"))?;
        if !(v.is_finite() && (0.0..=max).contains(&v)) {
            return Err(format!(
                "{s} is out of range: a finite number from 0 to {max}"
            ));
        }
        Ok(v)
    }
}

/// A whole number in `min..=max` (signed).
pub fn signed(
    min: i64,
    max: i64,
) -> impl Fn(&str) -> Result<i64, String> + Clone + Send + Sync + 'static {
    whole(min, max)
}

#[cfg(test)]
mod tests {
    #[test]
    fn bounds() {
        let c = super::count(1, 10);
        assert_eq!(c("3"), Ok(3));
        assert!(c("0").unwrap_err().contains("from 1 to 10"));
        assert!(c("-1").is_err() && c("x").is_err() && c("99999999999999999999999").is_err());
        let p = super::positive(10.0);
        assert_eq!(p("0.5"), Ok(0.5));
        for bad in ["0", "-1", "NaN", "inf", "11", "1e30"] {
            assert!(p(bad).is_err(), "{bad}");
        }
        let n = super::non_negative(1.0);
        assert_eq!(n("0"), Ok(0.0));
        for bad in ["-0.1", "NaN", "inf", "1.5"] {
            assert!(n(bad).is_err(), "{bad}");
        }
        let s = super::signed(-5, 5);
        assert_eq!(s("-5"), Ok(-5));
        assert!(s("6").is_err());
    }
}
