//! Real time is a property of every episode: with default settings, each of three episodes has
//! exactly one real-time thread (the control thread, alone on its core), no inference, pool,
//! capture or robot thread may run on the control core, and no deadline is missed. Read from
//! the run's own per-episode thread census (`threads` line), taken while the episode runs.
//! The default bundle (MoWAM-mini) and settings, as a user runs them.

mod common;

use common::*;

/// (real-time groups, other groups) of one `threads` line: (names, cores) each.
type Groups = Vec<(Vec<String>, Vec<usize>)>;

fn parse_groups(part: &str) -> Groups {
    if part.trim() == "none" {
        return vec![];
    }
    part.split(';')
        .map(|g| {
            let g = g.trim();
            let (names, cores) = g.rsplit_once(" [").expect("`names [cores]`");
            let names = names
                .split(", ")
                .map(|n| n.split(" x").next().unwrap().to_string())
                .collect();
            let cores = cores
                .trim_end_matches(']')
                .split(',')
                .map(|c| c.parse().unwrap())
                .collect();
            (names, cores)
        })
        .collect()
}

fn episodes(out: &str) -> Vec<(Groups, Groups, u64)> {
    let mut eps = vec![];
    let mut misses = None;
    for line in out.lines().map(str::trim) {
        if let Some(rest) = line.strip_prefix("control jitter") {
            let n = rest.rsplit("deadline misses").next().unwrap().trim();
            misses = Some(n.parse::<u64>().unwrap());
        }
        if let Some(rest) = line.strip_prefix("threads") {
            let rest = rest.trim().strip_prefix("real-time: ").unwrap();
            let (rt, other) = rest.split_once(" | other: ").unwrap();
            eps.push((
                parse_groups(rt),
                parse_groups(other),
                misses.take().unwrap(),
            ));
        }
    }
    eps
}

fn check_every_episode(extra: &[&str]) {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (code, out, err) = run(mowam_run()
        .args(["run", "--quiet", "--episodes", "3", "--duration", "2"])
        .args(extra));
    assert_eq!(code, 0, "{err}");
    let eps = episodes(&out);
    assert_eq!(eps.len(), 3, "a thread census per episode:\n{out}");
    let granted = !err.contains("not granted");
    if !granted {
        eprintln!("no real-time privileges here: checking placement only\n{err}");
    }
    for (i, (rt, other, misses)) in eps.iter().enumerate() {
        let rt_names: Vec<&String> = rt.iter().flat_map(|(n, _)| n).collect();
        if granted {
            assert_eq!(
                rt_names,
                vec!["mowam-control"],
                "episode {i}: exactly one real-time thread\n{out}"
            );
            assert_eq!(*misses, 0, "episode {i}: deadline misses\n{out}");
        } else {
            assert!(rt_names.is_empty(), "episode {i}: {out}");
        }
        if cores < 2 {
            continue;
        }
        let control_core = *rt
            .first()
            .map(|(_, c)| c)
            .or_else(|| {
                other
                    .iter()
                    .find(|(n, _)| n.iter().any(|n| n == "mowam-control"))
                    .map(|(_, c)| c)
            })
            .expect("the control thread is in the census")
            .first()
            .unwrap();
        let mut seen_workers = 0;
        for (names, allowed) in other {
            for n in names {
                let worker = [
                    "mowam-infer",
                    "mowam-ort-pool",
                    "mowam-observe",
                    "mowam-robot",
                ]
                .iter()
                .any(|w| n.starts_with(w));
                if worker {
                    seen_workers += 1;
                    assert!(
                        !allowed.contains(&control_core),
                        "episode {i}: {n} may run on the control core {control_core}\n{out}"
                    );
                }
            }
        }
        assert!(
            seen_workers >= 3,
            "episode {i}: workers in the census\n{out}"
        );
    }
}

#[test]
fn every_episode_keeps_one_real_time_thread_and_a_free_control_core() {
    check_every_episode(&[]);
}

#[test]
fn onnx_runtime_pool_threads_stay_off_the_control_core_whatever_intra_threads_says() {
    // More intra-op threads than this machine has cores: ONNX Runtime really makes a pool.
    let (code, out, err) =
        run(mowam_run().args(["run", "--quiet", "--duration", "1", "--intra-threads", "3"]));
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("mowam-ort-pool"),
        "the pool's threads are in the census:\n{out}"
    );
    check_every_episode(&["--intra-threads", "3"]);
}
