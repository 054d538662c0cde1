//! The thread pool every command runs on ([`run_on_pool`]), and how its spare thread waits for
//! work between parallel passes ([`WaitPolicy`]).
//!
//! The kernels (`ops`) and burn-flex split their work with rayon. A training step at the cpu
//! width is thousands of parallel passes of 10-100 microseconds with serial work between them
//! (Burn's element-wise ops, the autodiff graph's bookkeeping, weight packing). A rayon thread
//! that finds no work soon parks itself, and waking it takes a system call on the splitting
//! thread and a trip through the scheduler for the woken one, by which time most of a short
//! pass's tasks are done (in `perf` of the README's first command on a 2-core Zen 5, the other
//! pool thread spent 10.8% of all samples in the kernel: parking, woken, yielding). So, as
//! OpenMP runtimes do (PyTorch's included: `OMP_WAIT_POLICY`), the pool's spare thread spins
//! for work while a command runs, and naps once there has been none for a while ([`SPIN_FOR`]).
//! A scheduling change only: every pass's sums are the same under any scheduling.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Runs `job` on one of the threads of rayon's global pool (called from outside any pool) and
/// returns what it returns: call it in `main` around the whole command, after
/// [`crate::keep_freed_memory`].
///
/// Split from a thread outside the pool, each parallel pass hands all of its work to the pool's
/// threads and puts the caller to sleep until they are done, then wakes it: two hand-offs between
/// threads per pass. Split from a thread of the pool, the caller runs its own part and takes back
/// the rest while it waits. On a 2-core AMD EPYC (Zen 3) that made cpu-width training steps
/// 4-29% faster (the means of four to six rounds in turn), the README's first command 19% (73 s
/// against 90 s on average; docs/benchmarks.md). Called from a thread of a rayon pool already,
/// it runs `job` in place. A panic in `job` resumes on the caller's thread.
///
/// Called from outside the pool with [`WaitPolicy::Active`] (the default) and a pool of two
/// threads or more, a spinner is started with `job` ([`Spinning::start`]; none if another
/// command's runs): one other thread of the pool spins for work ([`spin_for_work`]) until `job`
/// returns (and the task it runs then is done) or [`wait_passively`] is called. Its soundness
/// needs `job`'s work to reach the pool only through its own thread's deque (`join`, `scope`,
/// parallel iterators), not `rayon::broadcast`: see [`Spinning::start`].
pub fn run_on_pool<R: Send>(job: impl FnOnce() -> R + Send) -> R {
    /// The pool's threads get the main thread's usual stack (8 MiB on Linux, where a spawned
    /// thread's default is 2 MiB), as the command that ran on the main thread now runs on one.
    const STACK_BYTES: usize = 8 << 20;
    // An error only says that the global pool already exists (something used rayon first): the
    // command then runs on that pool, as it is.
    let _ = rayon::ThreadPoolBuilder::new().stack_size(STACK_BYTES).build_global();
    let from_outside = rayon::current_thread_index().is_none();
    let spin = from_outside && rayon::current_num_threads() > 1 && WaitPolicy::chosen() == WaitPolicy::Active;
    // `rayon::scope` runs its closure on a thread of the global pool when called from outside
    // it (and in place when called from inside), and returns once the spinner has returned too.
    rayon::scope(|scope| {
        let _spinning = spin.then(|| Spinning::start(scope));
        job()
    })
}

/// How the pool's spare thread waits for work while a command runs: `DECOMPDN_WAIT_POLICY=
/// active|passive` in the environment (read once), as OpenMP's `OMP_WAIT_POLICY`; active where
/// it is not set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WaitPolicy {
    /// One spare thread spins for work ([`spin_for_work`]): the faster steps, and up to a core's
    /// worth of CPU time more while the command's own thread works alone.
    Active,
    /// rayon's own: a thread without work parks itself until a new task wakes it.
    Passive,
}

impl WaitPolicy {
    /// The policy of this process, decided once.
    pub fn chosen() -> WaitPolicy {
        static POLICY: std::sync::OnceLock<WaitPolicy> = std::sync::OnceLock::new();
        *POLICY.get_or_init(|| {
            let value = std::env::var("DECOMPDN_WAIT_POLICY");
            WaitPolicy::parse(value.as_deref().ok()).unwrap_or_else(|other| {
                eprintln!("note: DECOMPDN_WAIT_POLICY={other:?} is not \"active\" or \"passive\"; using active");
                WaitPolicy::Active
            })
        })
    }

    /// The policy an environment value names (`None` or empty: the default), else the value.
    fn parse(value: Option<&str>) -> Result<WaitPolicy, String> {
        match value {
            None | Some("") => Ok(WaitPolicy::Active),
            Some(v) if v.eq_ignore_ascii_case("active") => Ok(WaitPolicy::Active),
            Some(v) if v.eq_ignore_ascii_case("passive") => Ok(WaitPolicy::Passive),
            Some(other) => Err(other.to_string()),
        }
    }
}

/// Whether a spinner is running (or about to): at most one at a time in the process, so that
/// two spinners can never each wait for the other's command to end (see [`Spinning::start`]).
static SPINNER: AtomicBool = AtomicBool::new(false);

/// Set when the spinner's job has returned or unwound, or by [`wait_passively`]: the running
/// spinner returns. Cleared when the next one starts, which is only after the last one has
/// returned ([`SPINNER`]), so one flag serves every command (process-wide: there is one
/// spinner at most, and one command per process but in tests).
static STOP_SPINNING: AtomicBool = AtomicBool::new(false);

/// From now until the command ends, the pool's threads wait for work as rayon's own do
/// ([`WaitPolicy::Passive`]): for a command whose measure is the process's CPU time
/// (`train.budget_clock = "cpu"`), which the spinner's polling would be charged to.
pub fn wait_passively() {
    STOP_SPINNING.store(true, Ordering::Release);
}

/// The spinner of one [`run_on_pool`] call: started before its job, told to stop when the job
/// returns or unwinds (on drop).
struct Spinning;

impl Spinning {
    /// Spawns the spinner into `scope` unless one is running already (another command running
    /// on the pool meanwhile, as tests do): then none, and `None` here is fine too.
    ///
    /// Why it cannot deadlock: the spinner is the first task the job's thread (`home`) pushes
    /// onto its deque (empty then: a thread takes injected work only with its deque empty), and
    /// a thief takes the oldest task of a deque first, so no part of the job reaches another
    /// thread before the spinner has left the home deque; whichever thread took it had none of
    /// the job's work below it. The home thread pops its deque newest first, so it reaches the
    /// spinner only with none of the job above it, and then returns from it at once. So the
    /// spinner never waits for the job on top of the job's own frames; above another command's
    /// work it only delays that work until this job ends, and with one spinner at a time no two
    /// can wait on each other. This holds while the job's work goes through its thread's deque:
    /// a `rayon::broadcast` (which no code here uses) reaches every thread's own queue first,
    /// so a thread waiting inside one could take the spinner on top of it.
    fn start(scope: &rayon::Scope<'_>) -> Option<Spinning> {
        if SPINNER.compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire).is_err() {
            return None;
        }
        STOP_SPINNING.store(false, Ordering::Release);
        let home = rayon::current_thread_index();
        scope.spawn(move |_| {
            if rayon::current_thread_index() != home {
                spin_for_work();
            }
            SPINNER.store(false, Ordering::Release);
        });
        Some(Spinning)
    }
}

impl Drop for Spinning {
    fn drop(&mut self) {
        STOP_SPINNING.store(true, Ordering::Release);
    }
}

/// How long the spinner keeps polling after the last task it ran: longer than the serial
/// stretches of a training step (at most a few milliseconds), shorter than loading a frame.
const SPIN_FOR: Duration = Duration::from_millis(5);

/// The spinner's first and longest nap once it has had no work for [`SPIN_FOR`]: a pass that
/// starts during a nap runs on the threads that are awake until the nap ends.
const FIRST_NAP: Duration = Duration::from_micros(50);
const LONGEST_NAP: Duration = Duration::from_millis(1);

/// Runs the pool's tasks on this (pool) thread as they come until [`STOP_SPINNING`]:
/// polls for a task (`rayon::yield_now`, which takes one from this thread's deque, another
/// thread's or the pool's queue), now and then yielding the core to other runnable threads;
/// after [`SPIN_FOR`] without a task, naps of [`FIRST_NAP`] doubling to [`LONGEST_NAP`] between
/// polls, until a task comes.
fn spin_for_work() {
    /// Idle polls between two offers of the core to other runnable threads (`sched_yield`: a
    /// system call, so not at every poll).
    const POLLS_PER_YIELD: u32 = 32;
    /// Pauses (`spin_loop`, tens of cycles to about 150 each, by CPU) between two idle polls: a
    /// poll reads the other threads' deques, whose cache lines their owners then fetch back.
    const PAUSES_PER_POLL: u32 = 16;
    #[cfg(test)]
    tests::SPINNING_NOW.store(true, Ordering::Release);
    let (mut last_task, mut nap, mut polls) = (Instant::now(), FIRST_NAP, 0u32);
    while !STOP_SPINNING.load(Ordering::Acquire) {
        if rayon::yield_now() == Some(rayon::Yield::Executed) {
            (last_task, nap) = (Instant::now(), FIRST_NAP);
        } else if last_task.elapsed() < SPIN_FOR {
            polls = polls.wrapping_add(1);
            if polls % POLLS_PER_YIELD == 0 {
                std::thread::yield_now();
            } else {
                (0..PAUSES_PER_POLL).for_each(|_| std::hint::spin_loop());
            }
        } else {
            std::thread::sleep(nap);
            nap = (nap * 2).min(LONGEST_NAP);
        }
    }
    #[cfg(test)]
    tests::SPINNING_NOW.store(false, Ordering::Release);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    /// Whether a spinner is in its loop now (set and cleared by [`spin_for_work`]).
    pub(super) static SPINNING_NOW: AtomicBool = AtomicBool::new(false);

    /// Waits up to `limit` for `cond`; whether it came.
    fn wait_for(cond: impl Fn() -> bool, limit: Duration) -> bool {
        let start = Instant::now();
        while !cond() && start.elapsed() < limit {
            std::thread::sleep(Duration::from_millis(1));
        }
        cond()
    }

    /// The tests of this module one at a time: each reads whether a spinner runs, which a
    /// command of another of them running meanwhile would change.
    fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
        static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
        SERIAL.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// The job runs on a thread of the global pool (not the caller's), a parallel pass inside
    /// it gives the right sum, a nested call runs in place, and the job's result and panics
    /// come back to the caller.
    #[test]
    fn run_on_pool_runs_the_job_on_a_pool_thread() {
        let _serial = one_at_a_time();
        let caller = std::thread::current().id();
        let (index, thread, sum, spinning) = run_on_pool(|| {
            let sum: u64 = (0..10_000u64).into_par_iter().map(|v| v * v).sum();
            (
                rayon::current_thread_index(),
                std::thread::current().id(),
                sum,
                SPINNER.load(Ordering::Acquire),
            )
        });
        assert!(index.is_some(), "the job ran outside rayon's pool");
        let want_spinner = rayon::current_num_threads() > 1 && WaitPolicy::chosen() == WaitPolicy::Active;
        assert_eq!(spinning, want_spinner, "a spinner while the job ran");
        assert!(!SPINNER.load(Ordering::Acquire), "the spinner outlived its command");
        assert_ne!(thread, caller);
        assert_eq!(sum, (0..10_000u64).map(|v| v * v).sum::<u64>());
        // Called again from inside the pool, it runs in place.
        let nested = run_on_pool(|| {
            let outer = std::thread::current().id();
            run_on_pool(move || std::thread::current().id() == outer)
        });
        assert!(nested, "a nested call moved to another thread");
        let caught = std::panic::catch_unwind(|| run_on_pool(|| panic!("the job's panic")));
        let message = caught.expect_err("the panic was lost");
        assert_eq!(message.downcast_ref::<&str>(), Some(&"the job's panic"));
        assert!(!SPINNER.load(Ordering::Acquire), "the spinner outlived a panicking command");
    }

    /// A job that panics while its spinner spins stops the spinner, and the panic comes back to
    /// the caller. A spinner that went on would hang the call, so it runs on a thread of its own
    /// and the test fails when it has not returned within a minute.
    #[test]
    fn a_panicking_command_stops_its_spinner() {
        let _serial = one_at_a_time();
        if rayon::current_num_threads() < 2 || WaitPolicy::chosen() == WaitPolicy::Passive {
            return; // no spinner on this machine or in this environment
        }
        let (sent, returned) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let caught = std::panic::catch_unwind(|| {
                run_on_pool(|| {
                    let spun = wait_for(|| SPINNING_NOW.load(Ordering::Acquire), Duration::from_secs(30));
                    std::panic::panic_any(spun)
                })
            });
            let _ = sent.send(caught.err().and_then(|e| e.downcast::<bool>().ok()).map(|spun| *spun));
        });
        let spun = returned
            .recv_timeout(Duration::from_secs(60))
            .expect("the panicking command did not return: its spinner went on");
        assert_eq!(spun, Some(true), "the spinner never spun, or the panic was lost");
        assert!(!SPINNER.load(Ordering::Acquire) && !SPINNING_NOW.load(Ordering::Acquire));
    }

    /// Commands started from several threads at once, each with nested parallel passes, all
    /// finish with the right sums (one of them gets the spinner, which may run another
    /// command's work on top of it, delaying its own command's return, but never waits for
    /// that work), and the spinner is gone once they have returned.
    #[test]
    fn concurrent_commands_with_a_spinner_all_finish() {
        let _serial = one_at_a_time();
        let sums: Vec<u64> = (0..4u64)
            .map(|t| {
                std::thread::spawn(move || {
                    run_on_pool(|| {
                        (0..20u64)
                            .map(|round| {
                                (0..2_000u64)
                                    .into_par_iter()
                                    .map(|v| (0..50u64).into_par_iter().map(|w| v * w + t + round).sum::<u64>())
                                    .sum::<u64>()
                            })
                            .sum()
                    })
                })
            })
            .collect::<Vec<_>>()
            .into_iter()
            .map(|h| h.join().expect("a command panicked"))
            .collect();
        for (t, sum) in sums.iter().enumerate() {
            let want: u64 = (0..20u64)
                .map(|round| {
                    (0..2_000u64)
                        .map(|v| (0..50u64).map(|w| v * w + t as u64 + round).sum::<u64>())
                        .sum::<u64>()
                })
                .sum();
            assert_eq!(*sum, want, "command {t}");
        }
        // No command runs now, so no spinner can have been left running.
        assert!(!SPINNER.load(Ordering::Acquire), "a spinner outlived its command");
    }

    /// [`wait_passively`] stops the spinner while the command still runs, and the next command
    /// has one again.
    #[test]
    fn waiting_passively_stops_the_spinner_until_the_command_ends() {
        let _serial = one_at_a_time();
        if rayon::current_num_threads() < 2 || WaitPolicy::chosen() == WaitPolicy::Passive {
            return; // no spinner to stop on this machine or in this environment
        }
        let stopped = run_on_pool(|| {
            assert!(SPINNER.load(Ordering::Acquire), "no spinner to stop");
            wait_passively();
            // Until the spinner has been taken and has returned: long for a loaded test run.
            wait_for(|| !SPINNER.load(Ordering::Acquire), Duration::from_secs(30))
        });
        assert!(stopped, "the spinner went on after wait_passively");
        assert!(run_on_pool(|| SPINNER.load(Ordering::Acquire)), "the next command had no spinner");
    }

    /// The environment's values: unset or empty is the default, either name in any case, and
    /// anything else is returned for the notice.
    #[test]
    fn wait_policy_values() {
        assert_eq!(WaitPolicy::parse(None), Ok(WaitPolicy::Active));
        assert_eq!(WaitPolicy::parse(Some("")), Ok(WaitPolicy::Active));
        assert_eq!(WaitPolicy::parse(Some("Active")), Ok(WaitPolicy::Active));
        assert_eq!(WaitPolicy::parse(Some("PASSIVE")), Ok(WaitPolicy::Passive));
        assert_eq!(WaitPolicy::parse(Some("spin")), Err("spin".to_string()));
    }
}
