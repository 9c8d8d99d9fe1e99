//! The work queue that rollouts and recordings share: independent jobs spread over worker
//! threads, each worker with its own state (an environment, an actor) built once.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Runs `job(&mut state, item)` for every item of `items` on `workers` threads (at least one,
/// at most one per item). Each worker builds its `state` once with `init`, inside a rayon pool
/// of one thread, so any network it runs stays on that worker: the workers are the parallelism.
/// Workers take the next item as they finish one. The first error stops every worker before
/// its next item and is returned; `pool_error` turns a failure to build a pool into one.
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
    let failed: Mutex<Option<E>> = Mutex::new(None);
    let fail = |e: E| {
        let mut f = failed.lock().expect("lock");
        if f.is_none() {
            *f = Some(e);
        }
    };
    std::thread::scope(|s| {
        for _ in 0..workers.clamp(1, items.len().max(1)) {
            s.spawn(|| {
                let pool = match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
                    Ok(p) => p,
                    Err(e) => return fail(pool_error(e.to_string())),
                };
                pool.install(|| {
                    let mut state = match init() {
                        Ok(s) => s,
                        Err(e) => return fail(e),
                    };
                    loop {
                        if failed.lock().expect("lock").is_some() {
                            return;
                        }
                        let Some(item) = items.get(next.fetch_add(1, Ordering::Relaxed)) else {
                            return;
                        };
                        if let Err(e) = job(&mut state, item) {
                            return fail(e);
                        }
                    }
                });
            });
        }
    });
    match failed.into_inner().expect("lock") {
        Some(e) => Err(e),
        None => Ok(()),
    }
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
    fn the_first_error_stops_the_work_and_is_returned() {
        let items: Vec<usize> = (0..1000).collect();
        let ran = AtomicUsize::new(0);
        let r = for_each_item(
            &items,
            2,
            || Ok::<_, String>(()),
            |_, &i| {
                ran.fetch_add(1, Ordering::Relaxed);
                if i == 10 {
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
}
