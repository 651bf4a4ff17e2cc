//! A brief property test of the scenario parser: thousands of mutated scenario files (lines
//! dropped, duplicated or swapped, characters replaced, numbers made huge, negative, NaN or
//! non-numeric) must each give a scenario or a one-line error naming something, never a panic.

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

#[test]
fn mutated_scenarios_never_panic() {
    let bases = [
        include_str!("../scenarios/cage.toml"),
        include_str!("../scenarios/side_wall.toml"),
        include_str!("../scenarios/cage_empty.toml"),
    ];
    let mut rng = Rng(20261213);
    let mut refused = 0;
    for case in 0..3000 {
        let src = mutate(bases[case % bases.len()], &mut rng);
        let result = std::panic::catch_unwind(|| Scenario::from_toml_str(&src));
        match result {
            Err(_) => panic!("parser panicked on case {case}:\n{src}"),
            Ok(Err(e)) => {
                refused += 1;
                let m = e.to_string();
                assert!(
                    !m.trim().is_empty() && !m.contains('\n'),
                    "case {case}: message {m:?}"
                );
            }
            Ok(Ok(_)) => {}
        }
    }
    // Most mutations break something; the test must actually exercise the error paths.
    assert!(
        refused > 1000,
        "only {refused} of 3000 mutated scenarios were refused"
    );
}
