//! sanerf: pose-free NeRF (SaNeRF, *Structure-Aware NeRF without Posed Camera via
//! Epipolar Constraint*) on the CPU, built as a pipeline of `bevy_ecs` stages.
//!
//! Every stage writes typed protobuf channels into its own MCAP file under
//! `runs/<run-id>/`; a stage is complete when its `StageEnd` is readable, and a
//! resumed run reloads complete stages from those files (see `DESIGN.md` §2).
//!
//! Layers: [`geom`] is pure math; [`formats`] reads scene files; [`channels`]
//! writes and reads the MCAP logs; [`stages`] holds one file per pipeline stage;
//! [`app`] builds the `World` and its schedules; [`runner`] drives a run.

pub mod app;
pub mod channels;
pub mod config;
pub mod formats;
pub mod geom;
pub mod metrics;
pub mod nn;
pub mod render;
pub mod rng;
pub mod runner;
pub mod stages;
pub mod synth;
pub mod train;

/// mimalloc serves every allocation of the binaries and tests that link sanerf. The system
/// allocator returns each large buffer of a training step (a hash table's gradient is 64 MB)
/// to the kernel and faults it back in, page by page, on the next step: a 504x378 fern run of
/// 4000 steps took 105 million minor page faults.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc's `mi_option_purge_delay` (the 16th of `mi_option_e` in mimalloc.h, v3, the
/// version that libmimalloc-sys builds by default), which libmimalloc-sys does not name.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps the memory that the process frees for its next allocations instead of returning it
/// to the kernel. mimalloc by default hands a freed page back after a second, about one
/// hash-grid training step, so that steps faulted their large buffers (the table gradient,
/// the kept encodings, the activations) back in page by page: 28 000 page faults in 8 steps of
/// `sanerf-bench train-step --field hashgrid --threads 1`, and 7 % of the step time (alternating
/// runs with and without). The resident size stays at the peak, which a training run reaches at
/// every step anyway. The binaries call it first.
pub fn retain_freed_memory() {
    #[expect(unsafe_code, reason = "setting a mimalloc option is an FFI call")]
    // SAFETY: `mi_option_set` stores an integer in mimalloc's option table (an atomic write);
    // -1 is the documented "never purge" value of this option.
    unsafe {
        libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1);
    }
}

/// The process's peak resident set size in bytes (`VmHWM` of `/proc/self/status`), where the
/// system gives it (Linux); the runs log it with their timing.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

fn parse_vm_hwm(status: &str) -> Option<u64> {
    let line = status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?;
    let kb = line.trim().strip_suffix("kB")?.trim().parse::<u64>().ok()?;
    Some(kb * 1024)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_peak_rss_is_read_from_vm_hwm() {
        let status =
            "Name:\tsanerf-run\nVmPeak:\t  900 kB\nVmHWM:\t  123456 kB\nVmRSS:\t 1000 kB\n";
        assert_eq!(super::parse_vm_hwm(status), Some(123_456 * 1024));
        assert_eq!(super::parse_vm_hwm("VmRSS:\t 1000 kB\n"), None);
        #[cfg(target_os = "linux")]
        assert!(super::peak_rss_bytes().is_some_and(|b| b > 0));
    }

    #[test]
    #[expect(unsafe_code, reason = "reading mimalloc options is an FFI call")]
    fn the_purge_delay_option_is_the_one_mimalloc_documents() {
        use libmimalloc_sys::{mi_option_get, mi_option_use_numa_nodes};
        assert_eq!(super::MI_OPTION_PURGE_DELAY + 1, mi_option_use_numa_nodes);
        // SAFETY: `mi_option_get` reads mimalloc's option table.
        let (delay, numa) = unsafe {
            (
                mi_option_get(super::MI_OPTION_PURGE_DELAY),
                mi_option_get(mi_option_use_numa_nodes),
            )
        };
        // Their defaults in mimalloc.h (v3): 1000 ms and 0.
        assert_eq!((delay, numa), (1000, 0), "option 15 is not purge_delay");
    }
}
