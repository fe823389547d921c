//! Choosing K from a latency budget.

use super::ProfilingError;

/// The largest K whose p99 chunk latency (ms) fits `budget_ms`, from `(K, p99)` measurements.
pub fn pick_candidates(measured: &[(usize, f64)], budget_ms: f64) -> Result<usize, ProfilingError> {
    check_budget(budget_ms)?;
    if let Some(k) = measured
        .iter()
        .filter(|(_, p99)| *p99 <= budget_ms)
        .map(|(k, _)| *k)
        .max()
    {
        return Ok(k);
    }
    let (k, p99_ms) = measured
        .iter()
        .copied()
        .min_by_key(|(k, _)| *k)
        .ok_or_else(|| ProfilingError::Request("no candidate counts were measured".into()))?;
    Err(ProfilingError::NothingFits {
        budget_ms,
        k,
        p99_ms,
    })
}

/// Checks `--latency-budget MS` before anything is measured: a positive, finite number.
pub fn check_budget(budget_ms: f64) -> Result<(), ProfilingError> {
    if budget_ms.is_finite() && budget_ms > 0.0 {
        Ok(())
    } else {
        Err(ProfilingError::Request(format!(
            "--latency-budget {budget_ms} ms: give a positive number of milliseconds"
        )))
    }
}

/// Parses `1,2,4,8`: positive, strictly increasing.
pub fn parse_candidates(list: &str) -> Result<Vec<usize>, ProfilingError> {
    let ks: Vec<usize> = list
        .split(',')
        .map(|s| {
            s.trim().parse::<usize>().ok().filter(|&k| k > 0).ok_or_else(|| {
                ProfilingError::Request(format!(
                    "candidates list {list:?}: {:?} is not a positive whole number (write e.g. 1,2,4,8)",
                    s.trim()
                ))
            })
        })
        .collect::<Result<_, _>>()?;
    if ks.windows(2).any(|w| w[0] >= w[1]) {
        return Err(ProfilingError::Request(format!(
            "candidates list {list:?} must be increasing, without repeats"
        )));
    }
    Ok(ks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_largest_fitting_k_wins() {
        let m = [(1, 10.0), (2, 14.0), (4, 22.0), (8, 41.0), (16, 80.0)];
        assert_eq!(pick_candidates(&m, 25.0).unwrap(), 4);
        assert_eq!(pick_candidates(&m, 41.0).unwrap(), 8);
        assert_eq!(pick_candidates(&m, 1000.0).unwrap(), 16);
        // A noisy, non-monotone curve: the largest K that fits, as measured.
        let noisy = [(1, 10.0), (2, 30.0), (4, 24.0)];
        assert_eq!(pick_candidates(&noisy, 25.0).unwrap(), 4);
    }

    #[test]
    fn nothing_fitting_names_the_smallest_k_and_its_latency() {
        let m = [(4, 22.0), (1, 10.5)];
        let e = pick_candidates(&m, 5.0).unwrap_err().to_string();
        assert!(
            e.contains("K = 1") && e.contains("10.50 ms") && e.contains("5 ms"),
            "{e}"
        );
        assert!(pick_candidates(&m, -1.0).is_err());
        assert!(pick_candidates(&[], 5.0).is_err());
    }

    #[test]
    fn candidate_lists_parse_strictly() {
        assert_eq!(parse_candidates("1, 2,4").unwrap(), vec![1, 2, 4]);
        assert!(parse_candidates("1,x")
            .unwrap_err()
            .to_string()
            .contains("\"x\""));
        assert!(parse_candidates("0").is_err());
        assert!(parse_candidates("4,2")
            .unwrap_err()
            .to_string()
            .contains("increasing"));
    }
}
