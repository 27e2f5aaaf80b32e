//! One module per subcommand: each has `Args` (clap) and `run(Args) -> anyhow::Result<()>`.

pub mod compare;
pub mod data;
pub mod eval;
pub mod plan;
pub mod predict;
pub mod train;

/// Where a model runs (`--device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceArg {
    /// The CPU kernels.
    Cpu,
    /// CUDA device N (candle ops; needs a build with `--features cuda`).
    Cuda(usize),
}

impl DeviceArg {
    /// Opens the device.
    pub fn open(self) -> anyhow::Result<candle_core::Device> {
        match self {
            Self::Cpu => Ok(candle_core::Device::Cpu),
            Self::Cuda(n) => candle_core::Device::new_cuda(n)
                .map_err(|e| anyhow::anyhow!("cannot open CUDA device {n}: {e}")),
        }
    }
}

/// `--device`: `cpu`, `cuda` or `cuda:N`; CUDA is refused by a build without it.
pub fn device(s: &str) -> Result<DeviceArg, String> {
    let cuda = match s {
        "cpu" => return Ok(DeviceArg::Cpu),
        "cuda" => 0,
        _ => match s.strip_prefix("cuda:").map(str::parse) {
            Some(Ok(n)) => n,
            _ => return Err(format!("{s:?} is not a device (cpu, cuda or cuda:N)")),
        },
    };
    if cfg!(feature = "cuda") {
        Ok(DeviceArg::Cuda(cuda))
    } else {
        Err("this d3g was built without CUDA; see scripts/build-cuda.sh".into())
    }
}

/// A score threshold from the command line: finite, in `[0, 1]` (a NaN or out-of-range
/// value would silently keep every object or none).
pub fn score_threshold(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{s} is not a score in [0, 1]"))
    }
}

/// An edge-probability threshold from the command line: finite, in `(0, 1]`. At 0 or below
/// every pair would be an edge, and a NaN would make every object look free to a robot.
pub fn edge_threshold(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if v.is_finite() && v > 0.0 && v <= 1.0 {
        Ok(v)
    } else {
        Err(format!("{s} is not an edge probability in (0, 1]"))
    }
}

/// A batch size from the command line: at least 1, at most
/// [`MAX_BATCH_SIZE`](d3g_train::limits::MAX_BATCH_SIZE).
pub fn batch_size(s: &str) -> Result<usize, String> {
    let n = s
        .parse::<usize>()
        .map_err(|_| format!("{s:?} is not a positive whole number"))?;
    d3g_train::limits::check_batch_size(n).map(|()| n)
}

/// A thread count from the command line: at least 1, at most
/// [`MAX_THREADS`](d3g_train::limits::MAX_THREADS).
pub fn threads(s: &str) -> Result<usize, String> {
    let n = s
        .parse::<usize>()
        .map_err(|_| format!("{s:?} is not a positive whole number"))?;
    d3g_train::limits::check_threads(n).map(|()| n)
}

/// A replica count from the command line: at least 1, at most
/// [`MAX_WORKERS`](d3g_train::limits::MAX_WORKERS).
pub fn workers(s: &str) -> Result<usize, String> {
    let max = d3g_train::limits::MAX_WORKERS;
    match s.parse::<usize>() {
        Ok(0) => Err("at least one worker computes a step".into()),
        Ok(n) if n > max => Err(format!(
            "{n} workers exceed the limit of {max} replicas (MAX_WORKERS)"
        )),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("{s:?} is not a positive whole number")),
    }
}

/// A sample limit from the command line: at least 1 (`--limit 0` would score nothing).
pub fn sample_limit(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("a limit of 0 evaluates no sample; give at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("{s:?} is not a positive whole number")),
    }
}
