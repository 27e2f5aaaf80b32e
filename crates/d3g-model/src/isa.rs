//! Which instruction set d3g's own CPU kernels run with.
//!
//! Every hot loop of the custom CPU ops (the fused edge stream and layer norm, batch norm
//! sums, im2col, the max pool's row update) exists in three compilations: the portable
//! x86-64 baseline (SSE2; the only one off x86-64), AVX2 + FMA (x86-64-v3: AMD Zen, Intel
//! since Haswell) and AVX-512 (F, VL, DQ). The best one this CPU has is used unless the environment
//! variable `D3G_ISA` (`baseline`, `avx2` or `avx512`) or [`set_override`] chooses another.
//!
//! The versions compute the same thing: the Rust loops are compiled without reassociation
//! or FMA contraction, so they agree bit for bit, and the hand-written pool kernels are
//! exact (a maximum and its index). Matrix products go through the `gemm` crate, which
//! picks its own micro-kernel from the CPU; its rounding differs between CPUs, which is why
//! no test asserts a training trajectory.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Mutex, OnceLock};

/// The environment variable that chooses the path.
pub const ENV_VAR: &str = "D3G_ISA";

/// An instruction-set level of the CPU kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Isa {
    /// The portable build (SSE2 on x86-64), runs everywhere.
    Baseline,
    /// AVX2 + FMA (x86-64-v3).
    Avx2,
    /// AVX-512 F + VL + DQ (with AVX2 + FMA).
    Avx512,
}

/// A path that cannot be chosen.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum IsaError {
    /// The name is none of `baseline`, `avx2`, `avx512`.
    #[error("unknown instruction set {name:?} (expected baseline, avx2 or avx512)")]
    Unknown {
        /// What was given.
        name: String,
    },
    /// This CPU lacks a feature the path is compiled for.
    #[error("this CPU cannot run the {isa} kernels: it lacks {missing}")]
    Unsupported {
        /// The path asked for.
        isa: Isa,
        /// The CPU features it lacks, comma-separated.
        missing: String,
    },
    /// `D3G_ISA` names a path that cannot be used.
    #[error("D3G_ISA={value}")]
    Env {
        /// The variable's value.
        value: String,
        /// Why it cannot be used.
        #[source]
        reason: Box<IsaError>,
    },
}

impl Isa {
    /// Every level, slowest first.
    pub const ALL: [Isa; 3] = [Isa::Baseline, Isa::Avx2, Isa::Avx512];

    /// The name used by `D3G_ISA`.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// The CPU features the path needs.
    pub fn features(self) -> &'static [&'static str] {
        match self {
            Isa::Baseline => &[],
            Isa::Avx2 => &["avx2", "fma"],
            Isa::Avx512 => &["avx2", "fma", "avx512f", "avx512vl", "avx512dq"],
        }
    }

    /// The features of [`Isa::features`] that this CPU lacks (empty: it can run the path).
    pub fn missing_features(self) -> Vec<&'static str> {
        self.features()
            .iter()
            .copied()
            .filter(|f| !cpu_has(f))
            .collect()
    }

    /// Whether this CPU can run the path.
    pub fn is_supported(self) -> bool {
        self.missing_features().is_empty()
    }

    /// The fastest path this CPU can run.
    pub fn detected() -> Isa {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(|| {
            Isa::ALL
                .into_iter()
                .rev()
                .find(|isa| isa.is_supported())
                .unwrap_or(Isa::Baseline)
        })
    }

    /// The paths this CPU can run, slowest first.
    pub fn available() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

    /// `Ok(self)` if this CPU can run it, else [`IsaError::Unsupported`].
    pub fn check(self) -> Result<Isa, IsaError> {
        let missing = self.missing_features();
        if missing.is_empty() {
            Ok(self)
        } else {
            Err(IsaError::Unsupported {
                isa: self,
                missing: missing.join(", "),
            })
        }
    }

    fn code(self) -> u8 {
        self as u8 + 1
    }

    fn from_code(c: u8) -> Option<Isa> {
        Isa::ALL.get(usize::from(c.checked_sub(1)?)).copied()
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Isa {
    type Err = IsaError;

    fn from_str(s: &str) -> Result<Isa, IsaError> {
        let name = s.trim().to_ascii_lowercase();
        Isa::ALL
            .into_iter()
            .find(|i| i.name() == name)
            .ok_or(IsaError::Unknown {
                name: s.to_string(),
            })
    }
}

#[cfg(target_arch = "x86_64")]
fn cpu_has(feature: &str) -> bool {
    match feature {
        "avx2" => std::arch::is_x86_feature_detected!("avx2"),
        "fma" => std::arch::is_x86_feature_detected!("fma"),
        "avx512f" => std::arch::is_x86_feature_detected!("avx512f"),
        "avx512vl" => std::arch::is_x86_feature_detected!("avx512vl"),
        "avx512dq" => std::arch::is_x86_feature_detected!("avx512dq"),
        _ => false,
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_has(_feature: &str) -> bool {
    false
}

/// The path chosen by `D3G_ISA`: `Ok(None)` when it is unset or empty, an error when it
/// names an unknown path or one this CPU cannot run. Programs call this at start-up to
/// refuse a bad value; the kernels themselves fall back to [`Isa::detected`] (with a
/// `tracing` warning) rather than fail in the middle of a step.
pub fn from_env() -> Result<Option<Isa>, IsaError> {
    let Some(value) = std::env::var_os(ENV_VAR) else {
        return Ok(None);
    };
    let value = value.to_string_lossy().into_owned();
    if value.trim().is_empty() {
        return Ok(None);
    }
    value
        .parse::<Isa>()
        .and_then(Isa::check)
        .map(Some)
        .map_err(|e| IsaError::Env {
            value,
            reason: Box::new(e),
        })
}

/// 0: not resolved yet; otherwise [`Isa::code`].
static ACTIVE: AtomicU8 = AtomicU8::new(0);

/// The path the kernels run now: the override, else `D3G_ISA`, else [`Isa::detected`].
#[inline]
pub fn active() -> Isa {
    match Isa::from_code(ACTIVE.load(Ordering::Relaxed)) {
        Some(isa) => isa,
        None => resolve(),
    }
}

#[cold]
fn resolve() -> Isa {
    let isa = from_env().unwrap_or_else(|e| {
        let fallback = Isa::detected();
        // `from_env`'s errors are `Env`, whose one source says why.
        let reason = std::error::Error::source(&e).map_or_else(String::new, |r| format!(": {r}"));
        tracing::warn!("{e}{reason}; the CPU kernels use {fallback}");
        Some(fallback)
    });
    let isa = isa.unwrap_or_else(Isa::detected);
    // A concurrent `set_override` wins.
    let _ = ACTIVE.compare_exchange(0, isa.code(), Ordering::Relaxed, Ordering::Relaxed);
    Isa::from_code(ACTIVE.load(Ordering::Relaxed)).unwrap_or(isa)
}

/// Makes every kernel run `isa` from now on (`None`: back to `D3G_ISA` or the detected
/// path). A path this CPU cannot run is refused.
pub fn set_override(isa: Option<Isa>) -> Result<(), IsaError> {
    match isa {
        Some(isa) => {
            isa.check()?;
            ACTIVE.store(isa.code(), Ordering::Relaxed);
        }
        None => ACTIVE.store(0, Ordering::Relaxed),
    }
    Ok(())
}

/// Runs `f` once for every path this CPU has, with the kernels switched to it, and logs
/// (`tracing`, info) which paths it skips; then restores the previous choice. Calls are serialised
/// (a process-wide lock), so that tests comparing paths do not switch each other's; do not
/// nest them. Code running at the same time outside `for_each_available` sees the switch
/// too, which is harmless: every path computes the same values.
pub fn for_each_available<E>(mut f: impl FnMut(Isa) -> Result<(), E>) -> Result<(), E> {
    static LOCK: Mutex<()> = Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let before = Isa::from_code(ACTIVE.load(Ordering::Relaxed));
    struct Restore(Option<Isa>);
    impl Drop for Restore {
        fn drop(&mut self) {
            ACTIVE.store(self.0.map_or(0, Isa::code), Ordering::Relaxed);
        }
    }
    let _restore = Restore(before);
    for isa in Isa::ALL {
        match isa.check() {
            Ok(isa) => {
                ACTIVE.store(isa.code(), Ordering::Relaxed);
                f(isa)?;
            }
            Err(e) => tracing::info!("skipping the {isa} kernels: {e}"),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for isa in Isa::ALL {
            assert_eq!(isa.name().parse::<Isa>(), Ok(isa));
            assert_eq!(isa.to_string().to_uppercase().parse::<Isa>(), Ok(isa));
        }
        let err = "avx3".parse::<Isa>().unwrap_err();
        assert!(err.to_string().contains("avx3"), "{err}");
    }

    #[test]
    fn baseline_runs_everywhere_and_detection_is_the_fastest_available() {
        assert!(Isa::Baseline.is_supported());
        let available = Isa::available();
        assert_eq!(available[0], Isa::Baseline);
        assert_eq!(available.last(), Some(&Isa::detected()));
        for isa in Isa::ALL {
            assert_eq!(isa.check().is_ok(), available.contains(&isa));
        }
    }

    #[test]
    fn an_unsupported_path_names_what_the_cpu_lacks() {
        for isa in Isa::ALL.into_iter().filter(|i| !i.is_supported()) {
            let err = set_override(Some(isa)).unwrap_err();
            let IsaError::Unsupported { missing, .. } = &err else {
                panic!("{err:?}")
            };
            assert!(!missing.is_empty());
            assert!(err.to_string().contains(isa.name()), "{err}");
        }
    }

    #[test]
    fn for_each_available_visits_every_supported_path_and_restores() {
        let before = active();
        let mut seen = Vec::new();
        for_each_available(|isa| {
            assert_eq!(active(), isa);
            seen.push(isa);
            Ok::<_, ()>(())
        })
        .unwrap();
        assert_eq!(seen, Isa::available());
        assert_eq!(active(), before);
    }
}
