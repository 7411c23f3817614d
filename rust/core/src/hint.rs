//! Software prefetch for the batch loop: a hint to the CPU, with no effect on any result.
//!
//! A batch of thousands of envs does not fit in the cache, so each env's step begins with
//! misses on its fields, then on the vectors they point to, one after another (its slices of
//! the outputs follow each other in memory, which the hardware prefetcher streams). Asking for
//! the next envs' lines while this one steps lets them arrive together (measured below). A
//! no-op off x86-64.
//!
//! Only worth it when the batch outgrows the last-level cache: a batch that stays in it is
//! slower with the requests (their instructions, and the hardware prefetcher does the rest).
//! Measured at paper_fig1_v0, B = 4096 (about 10 MB), 2 cores: +7.5% with an 8 MiB L3, -7%
//! with a 32 MiB one.

use std::sync::OnceLock;

/// The size in bytes of the host's last-level cache, as Linux reports it for cpu 0
/// (`/sys/devices/system/cpu/cpu0/cache/index*/`: the highest level's size); 8 MiB where it
/// cannot be read. Read once.
pub(crate) fn last_level_cache_bytes() -> usize {
    static BYTES: OnceLock<usize> = OnceLock::new();
    *BYTES.get_or_init(|| read_last_level_cache().unwrap_or(8 << 20))
}

fn read_last_level_cache() -> Option<usize> {
    let dir = std::fs::read_dir("/sys/devices/system/cpu/cpu0/cache").ok()?;
    let read = |p: std::path::PathBuf| std::fs::read_to_string(p).ok();
    dir.filter_map(|e| {
        let path = e.ok()?.path();
        let level: u32 = read(path.join("level"))?.trim().parse().ok()?;
        Some((level, parse_size(&read(path.join("size"))?)?))
    })
    .max()
    .map(|(_, bytes)| bytes)
}

/// "32768K", "1M" or "512" (bytes) as sysfs writes a cache size.
fn parse_size(s: &str) -> Option<usize> {
    let s = s.trim();
    let (digits, unit) = match s.as_bytes().last()? {
        b'K' => (&s[..s.len() - 1], 1 << 10),
        b'M' => (&s[..s.len() - 1], 1 << 20),
        b'G' => (&s[..s.len() - 1], 1 << 30),
        _ => (s, 1),
    };
    digits.parse::<usize>().ok()?.checked_mul(unit).filter(|&b| b > 0)
}

/// Asks for the cache line holding `x`.
#[inline(always)]
pub(crate) fn line<T>(x: &T) {
    #[cfg(target_arch = "x86_64")]
    safe_arch::prefetch_t0(x);
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}

/// Asks for every line of `s`: its first and last elements (all of a vector of up to 64
/// bytes), and one per 64 bytes in between.
#[inline(always)]
pub(crate) fn lines<T>(s: &[T]) {
    let (Some(first), Some(last)) = (s.first(), s.last()) else { return };
    line(first);
    if std::mem::size_of_val(s) > 64 {
        let step = (64 / std::mem::size_of::<T>().max(1)).max(1);
        for x in s.iter().step_by(step).skip(1) {
            line(x);
        }
    }
    line(last);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_sizes_read_as_sysfs_writes_them() {
        assert_eq!(parse_size("32768K\n"), Some(32 << 20));
        assert_eq!(parse_size("1M"), Some(1 << 20));
        assert_eq!(parse_size("512"), Some(512));
        assert_eq!(parse_size("0K"), None);
        assert_eq!(parse_size("K"), None);
        assert_eq!(parse_size("lots"), None);
        assert!(last_level_cache_bytes() >= 1 << 10);
    }
}
