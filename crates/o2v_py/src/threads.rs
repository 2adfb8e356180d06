//! The rayon thread pool used by every heavy call: size settable from Python, rebuilt after `fork`.

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use rayon::{ThreadPool, ThreadPoolBuilder};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Mutex};

struct PoolState {
    pid: u32,
    threads: usize,
    pool: Option<Arc<ThreadPool>>,
}

static POOL: Mutex<PoolState> = Mutex::new(PoolState {
    pid: 0,
    threads: 0,
    pool: None,
});

fn pool() -> PyResult<Arc<ThreadPool>> {
    let mut st = POOL.lock().unwrap_or_else(|e| e.into_inner());
    let pid = std::process::id();
    // a pool inherited through fork has no live threads in the child: build a fresh one
    if st.pool.is_none() || st.pid != pid {
        let threads = if st.threads == 0 {
            std::env::var("O2V_NUM_THREADS")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0)
        } else {
            st.threads
        };
        let p = ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("o2v-core-{i}"))
            .build()
            .map_err(|e| PyRuntimeError::new_err(format!("cannot start the thread pool: {e}")))?;
        st.pool = Some(Arc::new(p));
        st.pid = pid;
    }
    Ok(st.pool.clone().expect("pool was just built"))
}

/// Run `f` on the o2v thread pool with the GIL released; a panic becomes a RuntimeError instead of crossing into
/// Python.
pub fn run<T: Send>(py: Python<'_>, f: impl FnOnce() -> T + Send) -> PyResult<T> {
    let pool = pool()?;
    py.detach(|| catch_unwind(AssertUnwindSafe(|| pool.install(f))))
        .map_err(|e| {
            let msg = e
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            PyRuntimeError::new_err(format!("internal error in o2v_core: {msg}"))
        })
}

/// Set the number of worker threads of o2vmap's core (0 = one per core, or `$O2V_NUM_THREADS`).
#[pyfunction]
pub fn set_num_threads(n: crate::args::IntArg) -> PyResult<()> {
    let n: usize = n.within("n", 0, 1024)?;
    let mut st = POOL.lock().unwrap_or_else(|e| e.into_inner());
    st.threads = n;
    st.pool = None;
    Ok(())
}

/// The number of worker threads the core uses.
#[pyfunction]
pub fn num_threads() -> PyResult<usize> {
    Ok(pool()?.current_num_threads())
}
