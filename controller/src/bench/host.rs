//! What the host took from this machine while a benchmark ran: on a VM the hypervisor runs
//! other guests on our CPUs now and then ("steal" time), and a trip that falls in such a
//! moment waits for the CPU to come back, whatever the controller does.

/// Steal time of all CPUs so far, ns (`/proc/stat`, line `cpu`, 8th value), or `None` where
/// the kernel does not report it.
pub fn steal_ns() -> Option<u64> {
    parse_steal_ns(
        &std::fs::read_to_string("/proc/stat").ok()?,
        clock_ticks_per_s()?,
    )
}

fn clock_ticks_per_s() -> Option<u64> {
    // SAFETY: plain libc query.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (hz > 0).then_some(hz as u64)
}

/// The steal time in `/proc/stat` text, with `ticks_per_s` clock ticks a second.
fn parse_steal_ns(stat: &str, ticks_per_s: u64) -> Option<u64> {
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    let ticks: u64 = line.split_whitespace().nth(8)?.parse().ok()?;
    Some(ticks.saturating_mul(1_000_000_000 / ticks_per_s.max(1)))
}

/// CPUs online.
pub fn cpus() -> u64 {
    // SAFETY: plain libc query.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    n.max(1) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steal_is_the_eighth_value_of_the_cpu_line() {
        let stat = "cpu  2881294 85842 228961 919815 10005 0 2421 10352 0 0\n\
                    cpu0 1 2 3 4 5 6 7 8 0 0\nintr 5\n";
        assert_eq!(parse_steal_ns(stat, 100), Some(10352 * 10_000_000));
        assert_eq!(parse_steal_ns("cpu  1 2 3\n", 100), None, "too short");
        assert_eq!(parse_steal_ns("intr 5\n", 100), None, "no cpu line");
        assert_eq!(parse_steal_ns("cpu  1 2 3 4 5 6 7 x\n", 100), None);
    }
}
