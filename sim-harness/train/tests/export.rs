//! The exported file is the network that was trained: the firmware's engine loads it and
//! computes the trainer's own actions, and the file meets the model contract.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use xnav_policy::Policy;
use xnav_policy::{DEPTH_LEN, DEPTH_W};
use xnav_train::common::Task;
use xnav_train::net::{signed_halves_gain, Actor, EncCache};

fn scene(rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut d = vec![0.0f32; DEPTH_LEN];
    for (i, v) in d.iter_mut().enumerate() {
        let r = i / DEPTH_W;
        if r >= 45 {
            *v = 0.2 + 0.5 * (r - 45) as f32 / 35.0;
        }
    }
    let c0 = rng.gen_range(0..85);
    for r in 5..75 {
        for c in c0..c0 + 15 {
            d[r * DEPTH_W + c] = rng.gen_range(0.6..0.8);
        }
    }
    d
}

#[test]
fn the_firmware_flies_what_the_trainer_trained() {
    for (task, seed) in [(Task::Trees, 3u64), (Task::Stones, 4)] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor = Actor::new(task.actions(), signed_halves_gain(), &mut rng);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.onnx");
        xnav_train::dagger::export_actor(&path, &actor, task, Default::default()).unwrap();
        let mut p = Policy::load(&path).unwrap();
        assert_eq!(p.action_set().len(), task.actions());
        assert!(p.depth_gain().is_some(), "the gain travels in the file");
        let mut ec = EncCache::default();
        let mut hc = actor.head.cache();
        let mut worst = 0.0f32;
        for _ in 0..20 {
            let d = scene(&mut rng);
            let s: [f32; 6] = std::array::from_fn(|_| rng.gen_range(0.0..1.0));
            let want = actor.act(&d, &s, &mut ec, &mut hc);
            let mut img = Box::new([0.0f32; DEPTH_LEN]);
            img.copy_from_slice(&d);
            let got = p.forward(&img, &s);
            for k in 0..task.actions() {
                worst = worst.max((want[k] - got[k]).abs());
            }
        }
        assert!(
            worst < 1e-4,
            "{task:?}: trainer and firmware differ by {worst}"
        );
        let meta = p.meta();
        if task == Task::Trees {
            assert_eq!(meta.hold_height_m, Some(5.0));
            assert_eq!(meta.actions[0].high, 4.0);
        } else {
            assert_eq!(meta.hold_height_m, None);
        }
    }
}
