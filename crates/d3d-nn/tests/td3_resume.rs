//! TD3 (d3d-nn `td3`) resume: a learner rebuilt from saved nets and optimizer state takes
//! exactly the updates the original takes; without the optimizer state (moments from zero) it
//! does not.
//!
//! Its own test binary on purpose: the comparison is bit for bit, and the updates' target
//! smoothing noise comes from libtorch's one global generator, which every other test in a
//! shared process draws from on its own thread (a draw between `manual_seed` and `update` made
//! this test flake once in the lib binary). Here the one test is the only user of the generator.

use d3d_nn::replay::ReplayBuffer;
use d3d_nn::td3::{rng, Td3, Td3Config};
use rand::Rng;
use tch::{Device, Tensor};

/// Every tensor of the four networks, by name, as saved by [`Td3::save`].
fn weights(td3: &Td3, dir: &std::path::Path, name: &str) -> Vec<(String, Vec<f32>)> {
    let path = dir.join(format!("{name}.safetensors"));
    td3.save(&path).expect("save");
    let mut out: Vec<(String, Vec<f32>)> = Tensor::read_safetensors(&path)
        .expect("read")
        .into_iter()
        .map(|(k, t)| (k, Vec::try_from(t.flatten(0, -1)).expect("f32")))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn restored_learner_continues_exactly() {
    tch::set_num_threads(1);
    let mut rng = rng(1);
    let mut buf = ReplayBuffer::new(3, 2, 1000);
    for _ in 0..500 {
        let o: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        buf.push(&o, &a, rng.random_range(-1.0..1.0), &o, false, false);
    }
    let cfg = Td3Config {
        hidden: vec![16, 16],
        batch_size: 32,
        ..Td3Config::default()
    };
    let batches: Vec<_> = (0..12)
        .map(|_| buf.sample(32, &mut rng).expect("batch"))
        .collect();
    let make = |seed| Td3::new(cfg.clone(), 3, &[-1.0; 2], &[1.0; 2], seed, Device::Cpu);
    let mut a = make(0).expect("td3");
    for b in &batches[..7] {
        a.update(b).expect("update");
    }
    let dir = tempfile::tempdir().expect("tmp");
    let (nets, optim) = (
        dir.path().join("nets.safetensors"),
        dir.path().join("optim.safetensors"),
    );
    a.save(&nets).expect("save");
    a.save_optim(&optim).expect("save optim");
    let updates = a.updates;
    let restore = |with_optim: bool| {
        let mut b = make(9).expect("td3");
        b.load(&nets).expect("load");
        b.updates = updates;
        if with_optim {
            b.load_optim(&optim).expect("load optim");
        }
        b
    };
    let (mut exact, mut fresh) = (restore(true), restore(false));
    assert!(
        weights(&exact, dir.path(), "e0") == weights(&a, dir.path(), "a0"),
        "load did not restore the nets"
    );
    // the same target-smoothing noise for all three (libtorch's generator)
    for (i, b) in batches[7..].iter().enumerate() {
        for learner in [&mut a, &mut exact, &mut fresh] {
            tch::manual_seed(100 + i as i64);
            learner.update(b).expect("update");
        }
    }
    let after = weights(&a, dir.path(), "a");
    assert!(
        weights(&exact, dir.path(), "e") == after,
        "restored learner diverged"
    );
    assert!(
        weights(&fresh, dir.path(), "f") != after,
        "moments made no difference"
    );
}
