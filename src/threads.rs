//! Work spread over threads for the engine's own bookkeeping (the stages have their
//! own). Results keep the items' order, so nothing that follows depends on how many
//! threads there were.

/// `f` of every item, in the items' order, on up to `threads` threads, each with at
/// least `per_thread` items (a thread costs more than it saves on a few).
pub fn map<T: Sync, R: Send>(items: &[T], threads: usize, per_thread: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = threads.min(items.len() / per_thread.max(1)).max(1);
    if threads == 1 {
        return items.iter().map(&f).collect();
    }
    let chunk = items.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|part| scope.spawn(move || part.iter().map(f).collect::<Vec<_>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
            .collect()
    })
}

/// The machine's cores, for work that computes.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

#[cfg(test)]
mod tests {
    #[test]
    fn results_keep_the_items_order_whatever_the_threads() {
        let items: Vec<u64> = (0..1000).collect();
        let squares: Vec<u64> = items.iter().map(|x| x * x).collect();
        for threads in [1, 2, 3, 8] {
            assert_eq!(super::map(&items, threads, 1, |x| x * x), squares);
        }
        assert_eq!(super::map(&items, 8, 10_000, |x| x * x), squares);
        assert!(super::map(&[] as &[u64], 8, 1, |x| *x).is_empty());
    }
}
