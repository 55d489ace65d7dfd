//! A structure-aware fuzzer of the request surface (docs/server.md#request-fuzzer): proptest
//! generates hcg.v1 requests of every RPC (`calls`, from the parts in `requests`), valid ones
//! mixed with mutated ones, and drives the real handlers in-process against real pools built
//! once per run (`fixture`). Properties of every case: no panic escapes, no call hangs past its
//! deadline, every refusal is a status with a message (never INTERNAL or UNKNOWN), nobody but a
//! pool's owner gets anything from it, and the registry's usage comes back to its baseline
//! (under the limits) once the case is over. A fixed seed and case count (`HCG_FUZZ_CASES`,
//! `HCG_FUZZ_SEED` for a longer or another run) make a run repeatable.

mod calls;
mod fixture;
mod regressions;
mod requests;

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use proptest::test_runner::{Config, RngSeed, TestCaseError, TestRunner};
use prost::Message;
use tonic::Code;

use calls::{Call, Case, Reply};
use fixture::{Caller, Fixture, PoolRef};

/// Cases of the run in the test command (about a minute on two cores).
const DEFAULT_CASES: u32 = 600;
const DEFAULT_SEED: u64 = 34;
/// A case slower than this is printed (it is not a failure: `calls::DEADLINE` is).
const SLOW: Duration = Duration::from_secs(2);
const SHOWN_CHARS: usize = 800;

fn env_number(name: &str, default: u64) -> u64 {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not a number")),
        Err(_) => default,
    }
}

/// The RPCs of `SimulatorService` in the descriptor the server is built from.
fn service_rpcs() -> Vec<String> {
    let set = prost_types::FileDescriptorSet::decode(super::proto::FILE_DESCRIPTOR_SET)
        .expect("the service's descriptor");
    set.file
        .iter()
        .flat_map(|f| &f.service)
        .filter(|s| s.name() == "SimulatorService")
        .flat_map(|s| &s.method)
        .map(|m| m.name().to_string())
        .collect()
}

#[test]
fn every_rpc_is_fuzzed() {
    let mut rpcs = service_rpcs();
    rpcs.sort();
    let mut covered: Vec<String> = Call::NAMES.iter().map(|s| s.to_string()).collect();
    covered.sort();
    assert!(!rpcs.is_empty());
    assert_eq!(
        rpcs, covered,
        "the fuzzer's RPCs (service/fuzz/calls.rs) differ from the service's: list a new RPC in \
         `calls!` and `case`"
    );
}

/// What a run saw of one RPC.
#[derive(Default)]
struct Seen {
    cases: u32,
    ok: u32,
    refused: BTreeMap<&'static str, u32>,
    slowest: Duration,
}

/// Checks a refusal: a status a client can act on, with a message.
fn check_status(s: &tonic::Status) -> Result<(), String> {
    if s.message().trim().is_empty() {
        return Err(format!("a {:?} status without a message", s.code()));
    }
    if matches!(s.code(), Code::Internal | Code::Unknown | Code::Unavailable) {
        return Err(format!("a {:?} status: {}", s.code(), s.message()));
    }
    Ok(())
}

/// Whether `caller` may use the pool `pool` names.
fn owns(targets: &fixture::Targets, caller: Caller, pool: &PoolRef) -> bool {
    targets.pool(pool).is_some_and(|p| p.owner == caller)
}

/// Runs one case and checks its properties.
fn check_case(
    fx: &Fixture,
    case: Case,
    seen: &Mutex<BTreeMap<&'static str, Seen>>,
) -> Result<(), String> {
    let name = case.call.name();
    if std::env::var_os("HCG_FUZZ_VERBOSE").is_some() {
        println!("case: {}", shown(&case));
    }
    let started = Instant::now();
    let outcome = fx
        .rt
        .block_on(case.call.clone().run(fx.ctx.clone(), case.caller));
    let took = started.elapsed();
    if took > SLOW {
        println!("slow case ({:.1} s): {}", took.as_secs_f64(), shown(&case));
    }
    let usage = fx.ctx.service.registry.usage();
    let limits = &fx.ctx.service.registry.limits;
    if usage.envs > limits.max_envs_total || usage.bytes > limits.bytes.max_memory_bytes {
        return Err(format!("{name}: usage {usage:?} past the limits"));
    }
    let reply = outcome.map_err(|e| format!("{name}: {e}"))?;
    {
        let mut seen = seen.lock().unwrap();
        let s = seen.entry(name).or_default();
        s.cases += 1;
        s.slowest = s.slowest.max(took);
        match &reply {
            Reply::Ok => s.ok += 1,
            Reply::Refused(status) => {
                *s.refused.entry(code_name(status.code())).or_default() += 1;
            }
        }
    }
    match &reply {
        Reply::Refused(status) => check_status(status).map_err(|e| format!("{name}: {e}"))?,
        Reply::Ok => {
            if let Some(pool) = &case.pool
                && !owns(&fx.targets, case.caller, pool)
            {
                return Err(format!(
                    "{name}: {:?} was served a pool it does not own ({pool:?})",
                    case.caller
                ));
            }
        }
    }
    fx.settle(Duration::from_secs(60))
        .map_err(|e| format!("after {name}: {e}"))
}

/// The start of a case's debug form (its blobs and id lists can be megabytes).
fn shown(case: &Case) -> String {
    use std::fmt::Write;
    struct Capped(String);
    impl Write for Capped {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            let room = SHOWN_CHARS.saturating_sub(self.0.len());
            self.0.extend(s.chars().take(room));
            if self.0.len() >= SHOWN_CHARS {
                Err(std::fmt::Error)
            } else {
                Ok(())
            }
        }
    }
    let mut out = Capped(String::new());
    let _ = write!(out, "{case:?}");
    out.0
}

fn code_name(c: Code) -> &'static str {
    match c {
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::NotFound => "NOT_FOUND",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Internal => "INTERNAL",
        _ => "OTHER",
    }
}

/// The run: `HCG_FUZZ_CASES` cases (default 600) from seed `HCG_FUZZ_SEED` (default 34), with a
/// table per RPC at the end (`--nocapture` shows it).
#[test]
fn fuzz_the_request_surface() {
    let cases = env_number("HCG_FUZZ_CASES", DEFAULT_CASES as u64) as u32;
    let seed = env_number("HCG_FUZZ_SEED", DEFAULT_SEED);
    let started = Instant::now();
    let fx = Fixture::build();
    let built = started.elapsed();
    let seen = Mutex::new(BTreeMap::new());
    let mut runner = TestRunner::new(Config {
        cases,
        rng_seed: RngSeed::Fixed(seed),
        failure_persistence: None,
        // Shrinking replays cases on pools the earlier cases changed: a few tries name the
        // failing request well enough.
        max_shrink_iters: 32,
        max_shrink_time: 120_000,
        ..Config::default()
    });
    // The first failure as it happened; once the fixture is broken (a pool gone, usage off
    // its baseline) later cases, shrinking's included, fail at once.
    let first: Mutex<Option<(String, bool)>> = Mutex::new(None);
    let result = runner.run(&calls::case(&fx.targets), |case| {
        if let Some((e, true)) = &*first.lock().unwrap() {
            return Err(TestCaseError::fail(format!("the fixture is broken: {e}")));
        }
        let shown_case = shown(&case);
        check_case(&fx, case, &seen).map_err(|e| {
            let broken = fx.settle(Duration::from_secs(5)).is_err();
            first
                .lock()
                .unwrap()
                .get_or_insert_with(|| (format!("{e}\n  in {shown_case}"), broken));
            TestCaseError::fail(e)
        })
    });
    let seen = seen.into_inner().unwrap();
    print_table(&seen, cases, seed, built, started.elapsed());
    if let Err(e) = result {
        let (first, _) = first.into_inner().unwrap().unwrap_or_default();
        panic!("the fuzzer found a bug: {first}\n(proptest: {e})");
    }
    let missing: Vec<&str> = Call::NAMES
        .iter()
        .copied()
        .filter(|n| !seen.contains_key(n))
        .collect();
    assert!(
        missing.is_empty(),
        "no case of {missing:?} ran: raise their weights in calls::case"
    );
}

fn print_table(
    seen: &BTreeMap<&'static str, Seen>,
    cases: u32,
    seed: u64,
    built: Duration,
    total: Duration,
) {
    println!(
        "fuzzed {cases} cases (seed {seed}) in {:.1} s, the fixture built in {:.1} s",
        total.as_secs_f64(),
        built.as_secs_f64()
    );
    println!("| rpc | cases | ok | refused (code: count) | slowest (s) |");
    println!("| --- | ---: | ---: | --- | ---: |");
    for (name, s) in seen {
        let refused: Vec<String> = s.refused.iter().map(|(c, n)| format!("{c}: {n}")).collect();
        println!(
            "| {name} | {} | {} | {} | {:.2} |",
            s.cases,
            s.ok,
            refused.join(", "),
            s.slowest.as_secs_f64()
        );
    }
}
