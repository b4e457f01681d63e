//! Real-time set-up, done once in `main`: SCHED_FIFO, locked memory, CPU affinity.
//! Each step reports whether it was granted; the binary warns clearly when it was not.

/// What was granted (`LoopStats::realtime_flags` bits 0, 1, 2).
#[derive(Debug, Clone)]
pub struct RealtimeReport {
    pub fifo: Result<i32, String>,
    pub memory_locked: Result<(), String>,
    pub affinity: Result<Option<usize>, String>,
}

impl RealtimeReport {
    pub fn flags(&self) -> u32 {
        (self.fifo.is_ok() as u32)
            | ((self.memory_locked.is_ok() as u32) << 1)
            | ((matches!(self.affinity, Ok(Some(_))) as u32) << 2)
    }
}

fn errno_text() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Applies the requested real-time settings to the calling thread and process.
pub fn apply(priority: i32, lock_memory: bool, cpu: Option<usize>) -> RealtimeReport {
    let fifo = if priority == 0 {
        Err("disabled in the configuration (loop.realtime_priority = 0)".to_owned())
    } else {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: plain syscall on the calling thread with a valid parameter struct.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
            Ok(priority)
        } else {
            Err(format!(
                "sched_setscheduler(SCHED_FIFO, {priority}): {}",
                errno_text()
            ))
        }
    };
    let memory_locked = if !lock_memory {
        Err("disabled in the configuration (loop.lock_memory = false)".to_owned())
    } else {
        // SAFETY: mlockall takes flags only.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
            Ok(())
        } else {
            Err(format!("mlockall: {}", errno_text()))
        }
    };
    let affinity = match cpu {
        None => Ok(None),
        Some(cpu) if cpu >= libc::CPU_SETSIZE as usize => Err(format!(
            "cpu {cpu} is beyond the {} CPUs an affinity mask can name",
            libc::CPU_SETSIZE
        )),
        Some(cpu) => {
            // SAFETY: cpu_set_t is plain data; CPU_SET indexes within its fixed size (cpu was
            // bounded by the configuration check).
            unsafe {
                let mut set: libc::cpu_set_t = core::mem::zeroed();
                libc::CPU_SET(cpu, &mut set);
                if libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
                    Ok(Some(cpu))
                } else {
                    Err(format!("sched_setaffinity(cpu {cpu}): {}", errno_text()))
                }
            }
        }
    };
    RealtimeReport {
        fifo,
        memory_locked,
        affinity,
    }
}

/// Keeps the calling thread off `cpu`: its affinity becomes every CPU it may use now but
/// that one. Fails when that leaves none (or `cpu` is beyond an affinity mask).
pub fn avoid_cpu(cpu: usize) -> anyhow::Result<()> {
    if cpu >= libc::CPU_SETSIZE as usize {
        anyhow::bail!(
            "cpu {cpu} is beyond the {} CPUs an affinity mask can name",
            libc::CPU_SETSIZE
        );
    }
    // SAFETY: cpu_set_t is plain data; sched_getaffinity/sched_setaffinity get its exact size;
    // CPU_CLR/CPU_COUNT index within it (cpu checked above).
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        let size = core::mem::size_of::<libc::cpu_set_t>();
        if libc::sched_getaffinity(0, size, &mut set) != 0 {
            anyhow::bail!("sched_getaffinity: {}", errno_text());
        }
        libc::CPU_CLR(cpu, &mut set);
        if libc::CPU_COUNT(&set) == 0 {
            anyhow::bail!("no CPU is left for this process besides cpu {cpu}");
        }
        if libc::sched_setaffinity(0, size, &set) != 0 {
            anyhow::bail!("sched_setaffinity (all but cpu {cpu}): {}", errno_text());
        }
    }
    Ok(())
}

/// The kernel's real-time throttling share (`sched_rt_runtime_us / sched_rt_period_us`), or
/// `None` when throttling is off or unreadable.
pub fn rt_throttling_share() -> Option<f64> {
    let read = |p: &str| -> Option<f64> { std::fs::read_to_string(p).ok()?.trim().parse().ok() };
    let runtime = read("/proc/sys/kernel/sched_rt_runtime_us")?;
    let period = read("/proc/sys/kernel/sched_rt_period_us")?;
    if runtime < 0.0 || period <= 0.0 {
        return None;
    }
    Some(runtime / period)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpus_beyond_an_affinity_mask_are_refused_not_a_panic() {
        let report = apply(0, false, Some(1 << 20));
        assert!(report.affinity.unwrap_err().contains("beyond"));
        assert!(avoid_cpu(usize::MAX).is_err());
    }

    #[test]
    fn a_thread_that_avoids_a_cpu_keeps_off_it() {
        std::thread::spawn(|| {
            // SAFETY: plain syscall.
            let cpus = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
            if cpus < 2 {
                assert!(avoid_cpu(0).is_err(), "one CPU: nothing left");
                return;
            }
            avoid_cpu(0).unwrap();
            for _ in 0..100 {
                std::thread::yield_now();
                // SAFETY: plain syscall.
                assert_ne!(unsafe { libc::sched_getcpu() }, 0);
            }
        })
        .join()
        .unwrap();
    }
}
