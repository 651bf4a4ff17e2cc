//! A brief property test of the scenario parser and the run limits: thousands of mutations of
//! every shipped scenario file (lines dropped, duplicated or swapped, characters replaced,
//! numbers made huge, negative, NaN or non-numeric) must each give a scenario or a one-line
//! error naming something, never a panic.

use depsim::scenario::Scenario;

/// Deterministic pseudo-random numbers (splitmix64), so a failure can be replayed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn mutate(src: &str, rng: &mut Rng) -> String {
    let mut lines: Vec<String> = src.lines().map(|l| l.to_string()).collect();
    for _ in 0..1 + rng.below(3) {
        if lines.is_empty() {
            lines.push("[domain]".to_string());
        }
        let n = lines.len();
        let i = rng.below(n);
        match rng.below(7) {
            0 => {
                lines.remove(i);
            }
            1 => {
                let l = lines[i].clone();
                lines.insert(i, l);
            }
            2 => lines.swap(i, rng.below(n)),
            3 => {
                let mut b: Vec<char> = lines[i].chars().collect();
                if !b.is_empty() {
                    let k = rng.below(b.len());
                    b[k] = ['=', '[', ']', '"', '-', '0', 'x', ',', '.', ' ', '#'][rng.below(11)];
                }
                lines[i] = b.into_iter().collect();
            }
            4 => {
                let repl = [
                    "1e308", "-1e-3", "nan", "inf", "0", "\"text\"", "[1, 2]", "true", "-0.0",
                    "1e-30",
                ];
                if let Some(eq) = lines[i].find('=') {
                    lines[i] = format!("{}= {}", &lines[i][..eq], repl[rng.below(repl.len())]);
                }
            }
            5 => lines.insert(
                i,
                [
                    "[[particles]]",
                    "[domain]",
                    "[[electrodes]]",
                    "wall = \"z+\"",
                    "radiu = 1",
                ][rng.below(5)]
                .to_string(),
            ),
            _ => lines.truncate(i),
        }
    }
    lines.join("\n")
}

/// Every scenario file shipped in scenarios/ and scenarios/paper/.
fn shipped() -> Vec<(String, String)> {
    let root = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios"));
    let mut v = Vec::new();
    for dir in [root.clone(), root.join("paper")] {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                v.push((name, std::fs::read_to_string(&p).unwrap()));
            }
        }
    }
    v.sort();
    v
}

/// Mutations of every shipped scenario: the parser, and for what it accepts the limits a run
/// checks (crates/depsim/src/limits.rs), give a scenario or a one-line error, never a panic.
#[test]
fn mutated_scenarios_never_panic() {
    let bases = shipped();
    assert!(bases.len() >= 30, "{} shipped scenarios", bases.len());
    let mut rng = Rng(20261213);
    let (mut refused, mut limited) = (0, 0);
    let cases = 120 * bases.len();
    for case in 0..cases {
        let (name, base) = &bases[case % bases.len()];
        let src = mutate(base, &mut rng);
        let result = std::panic::catch_unwind(|| {
            Scenario::from_toml_str(&src).map(|sc| {
                let run = depsim::limits::check_run(&sc).map(|_| ());
                let steps = depsim::limits::check_steps(&sc, false);
                run.and(steps).err().map(|r| r.message)
            })
        });
        let one_line = |m: &str| !m.trim().is_empty() && !m.contains('\n');
        match result {
            Err(_) => panic!("panicked on case {case} (a mutation of {name}):\n{src}"),
            Ok(Err(e)) => {
                refused += 1;
                let m = e.to_string();
                assert!(one_line(&m), "case {case} ({name}): message {m:?}");
            }
            Ok(Ok(Some(m))) => {
                limited += 1;
                assert!(one_line(&m), "case {case} ({name}): limit message {m:?}");
            }
            Ok(Ok(None)) => {}
        }
    }
    // Most mutations break something; the test must actually exercise the error paths.
    assert!(
        refused > cases / 3,
        "only {refused} of {cases} mutated scenarios were refused"
    );
    eprintln!("{cases} mutations: {refused} refused by the parser, {limited} by the run limits");
}
