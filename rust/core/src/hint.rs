//! Software prefetch for the batch loop: a hint to the CPU, with no effect on any result.
//!
//! A batch of thousands of envs does not fit in the cache, so each env's step begins with
//! misses on its fields, then on the vectors they point to, one after another (its slices of
//! the outputs follow each other in memory, which the hardware prefetcher streams). Asking for
//! the next envs' lines while this one steps lets them arrive together (measured in the
//! README's section on batched stepping). A no-op off x86-64.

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
