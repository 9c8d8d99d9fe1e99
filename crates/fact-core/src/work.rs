//! The one work queue of the project: independent jobs (rollouts, recorded episodes, video
//! files, frames) spread over worker threads that take the next item as they finish one.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Runs `job(&mut state, item)` for every item of `items` on `workers` threads (at least one,
/// at most one per item), each worker building its `state` once with `init` (an environment,
/// an actor). Each worker runs inside a rayon pool of one thread of its own, so any network or
/// parallel iterator it runs stays on it: the workers are the parallelism; `pool_error` turns
/// a failure to build that pool into an error. After an error no worker starts another item,
/// and the error of the first failing item by order is returned: items are handed out in
/// order, so every item before it had started, and each started item finishes.
pub fn for_each_item<T, S, E>(
    items: &[T],
    workers: usize,
    init: impl Fn() -> Result<S, E> + Sync,
    job: impl Fn(&mut S, &T) -> Result<(), E> + Sync,
    pool_error: impl Fn(String) -> E + Sync,
) -> Result<(), E>
where
    T: Sync,
    E: Send,
{
    let next = AtomicUsize::new(0);
    // The failing item's index (`usize::MAX`: a worker's `init`) and its error.
    let failed: Mutex<Option<(usize, E)>> = Mutex::new(None);
    let fail = |k: usize, e: E| {
        let mut f = failed.lock().expect("lock");
        if f.as_ref().is_none_or(|(first, _)| k < *first) {
            *f = Some((k, e));
        }
    };
    std::thread::scope(|s| {
        for _ in 0..workers.clamp(1, items.len().max(1)) {
            s.spawn(|| {
                let pool = match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
                    Ok(p) => p,
                    Err(e) => return fail(usize::MAX, pool_error(e.to_string())),
                };
                pool.install(|| {
                    let mut state = match init() {
                        Ok(s) => s,
                        Err(e) => return fail(usize::MAX, e),
                    };
                    loop {
                        if failed.lock().expect("lock").is_some() {
                            return;
                        }
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(item) = items.get(k) else { return };
                        if let Err(e) = job(&mut state, item) {
                            return fail(k, e);
                        }
                    }
                });
            });
        }
    });
    match failed.into_inner().expect("lock") {
        Some((_, e)) => Err(e),
        None => Ok(()),
    }
}

/// `f` of every item, in order, on one thread per core ([`for_each_item`]: the first error by
/// item order is returned, and no item is started after it).
pub fn par_map<T, R, E>(
    items: &[T],
    f: impl Fn(&T) -> Result<R, E> + Sync,
    pool_error: impl Fn(String) -> E + Sync,
) -> Result<Vec<R>, E>
where
    T: Sync,
    R: Send,
    E: Send,
{
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get());
    let indexed: Vec<(usize, &T)> = items.iter().enumerate().collect();
    let out: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    for_each_item(
        &indexed,
        workers,
        || Ok(()),
        |_, &(k, item)| {
            let r = f(item)?;
            out.lock().expect("lock")[k] = Some(r);
            Ok(())
        },
        pool_error,
    )?;
    Ok(out
        .into_inner()
        .expect("lock")
        .into_iter()
        .map(|r| r.expect("every item ran"))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_item_runs_once_with_its_workers_own_state() {
        let items: Vec<usize> = (0..50).collect();
        let seen = Mutex::new(Vec::new());
        let inits = AtomicUsize::new(0);
        for_each_item(
            &items,
            3,
            || {
                inits.fetch_add(1, Ordering::Relaxed);
                Ok::<_, String>(0usize)
            },
            |count, &i| {
                *count += 1;
                seen.lock().unwrap().push(i);
                Ok(())
            },
            |e| e,
        )
        .unwrap();
        let mut seen = seen.into_inner().unwrap();
        seen.sort();
        assert_eq!(seen, items);
        assert_eq!(inits.load(Ordering::Relaxed), 3);
    }

    #[test]
    fn the_first_error_by_order_stops_the_work_and_is_returned() {
        let items: Vec<usize> = (0..1000).collect();
        let ran = AtomicUsize::new(0);
        let r = for_each_item(
            &items,
            2,
            || Ok::<_, String>(()),
            |_, &i| {
                ran.fetch_add(1, Ordering::Relaxed);
                if i == 10 || i == 11 {
                    // The later item fails first in time; the earlier one is reported.
                    if i == 10 {
                        std::thread::sleep(std::time::Duration::from_millis(20));
                    }
                    Err(format!("item {i}"))
                } else {
                    Ok(())
                }
            },
            |e| e,
        );
        assert_eq!(r, Err("item 10".to_string()));
        assert!(
            ran.load(Ordering::Relaxed) < 100,
            "kept going after the error"
        );
        // A failing init is an error too, and no job runs.
        let r = for_each_item(
            &items,
            2,
            || Err::<(), _>("init".to_string()),
            |_, _| Ok(()),
            |e| e,
        );
        assert_eq!(r, Err("init".to_string()));
    }

    #[test]
    fn par_map_keeps_the_order_of_its_items() {
        let items: Vec<u64> = (0..200).collect();
        let out = par_map(&items, |&x| Ok::<_, String>(x * x), |e| e).unwrap();
        assert_eq!(out, items.iter().map(|x| x * x).collect::<Vec<_>>());
        let err = par_map(&items, |&x| if x >= 7 { Err(x) } else { Ok(x) }, |_| 0);
        assert_eq!(err, Err(7));
    }
}
