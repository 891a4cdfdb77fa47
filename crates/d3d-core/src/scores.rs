//! D4RL normalized scores: `100 · (R − min) / (max − min)` with the reference returns of
//! d4rl/infos.py (REF_MIN_SCORE / REF_MAX_SCORE), as listed in
//! ../shared/design/reference-facts.md. The same table serves v4 and v5 tasks.

/// Reference (random, expert) returns of one task family.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ScoreRef {
    /// D4RL's name for the task family (`hopper`, `door`, ...).
    pub name: &'static str,
    pub min: f64,
    pub max: f64,
}

const REFS: &[(&str, ScoreRef)] = &[
    (
        "Hopper",
        ScoreRef {
            name: "hopper",
            min: -20.272305,
            max: 3234.3,
        },
    ),
    (
        "Walker2d",
        ScoreRef {
            name: "walker2d",
            min: 1.629008,
            max: 4592.3,
        },
    ),
    (
        "HalfCheetah",
        ScoreRef {
            name: "halfcheetah",
            min: -280.178953,
            max: 12135.0,
        },
    ),
    (
        "Ant",
        ScoreRef {
            name: "ant",
            min: -325.6,
            max: 3879.7,
        },
    ),
    (
        "AdroitHandPen",
        ScoreRef {
            name: "pen",
            min: 96.262799,
            max: 3076.8331,
        },
    ),
    (
        "AdroitHandDoor",
        ScoreRef {
            name: "door",
            min: -56.512833,
            max: 2880.5693,
        },
    ),
    (
        "AdroitHandRelocate",
        ScoreRef {
            name: "relocate",
            min: -6.425911,
            max: 4233.8778,
        },
    ),
    (
        "AdroitHandHammer",
        ScoreRef {
            name: "hammer",
            min: -274.856578,
            max: 12794.1348,
        },
    ),
];

/// The reference returns for a Gymnasium ID (`Hopper-v4`, `AdroitHandDoor-v1`, ...), or a D4RL
/// family name (`hopper`, `door`), or a D4RL dataset name (`hopper-medium-v2`).
pub fn score_ref(id: &str) -> Option<ScoreRef> {
    let family = id.split('-').next().unwrap_or(id);
    REFS.iter()
        .find(|(gym, r)| *gym == family || r.name == family.to_ascii_lowercase())
        .map(|(_, r)| *r)
}

/// D4RL normalized score of an episode return (100 = expert, 0 = random).
pub fn normalized_score(id: &str, episode_return: f64) -> Option<f64> {
    score_ref(id).map(|r| 100.0 * (episode_return - r.min) / (r.max - r.min))
}

/// DAPG's and D4RL's per-episode success criterion on the Adroit tasks: an episode of `env_id`
/// succeeds when the task reported success on more than 25 of its steps (pen: 20 of its 100).
pub fn episode_succeeded(env_id: &str, success_steps: usize) -> bool {
    let min = if env_id.starts_with("AdroitHandPen") {
        20
    } else {
        25
    };
    success_steps > min
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_points_map_to_0_and_100() {
        for (gym, r) in REFS {
            let id = format!("{gym}-v4");
            assert!(normalized_score(&id, r.min).is_some_and(|s| s.abs() < 1e-12));
            assert!(normalized_score(&id, r.max).is_some_and(|s| (s - 100.0).abs() < 1e-12));
        }
    }

    #[test]
    fn names_resolve() {
        assert_eq!(score_ref("Hopper-v5").map(|r| r.name), Some("hopper"));
        assert_eq!(
            score_ref("hopper-medium-v2").map(|r| r.name),
            Some("hopper")
        );
        assert_eq!(
            score_ref("AdroitHandRelocate-v1").map(|r| r.name),
            Some("relocate")
        );
        assert_eq!(score_ref("door").map(|r| r.name), Some("door"));
        assert!(score_ref("CartPole-v1").is_none());
        // hopper: (1000 - (-20.272305)) / (3234.3 + 20.272305) * 100
        let s = normalized_score("Hopper-v4", 1000.0).unwrap_or(f64::NAN);
        assert!((s - 31.3488).abs() < 1e-3, "{s}");
    }
}
