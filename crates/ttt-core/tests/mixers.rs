//! Behaviour shared by every temporal mixer, through the public API: evaluation without
//! commit, permutation (in)variance, snapshot/restore, resets, and errors on bad input.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns

use ttt_core::init::{SplitMix64, random_mixer_weights};
use ttt_core::{
    Error, FastWeightState, LoadIssue, Matrix, Mixer, MixerConfig, MixerKind, MixerState, Pending,
    TemporalMixer, Weights,
};

const ALL: [MixerKind; 5] = [
    MixerKind::TttMlp,
    MixerKind::TttLinear,
    MixerKind::Gdn,
    MixerKind::KvAttention,
    MixerKind::None,
];

fn mixer(kind: MixerKind, dm: usize, nh: usize, seed: u64) -> Mixer {
    let cfg = MixerConfig::new(kind, dm, nh);
    let w = Weights::new(random_mixer_weights(&cfg, "head.blocks.0.temporal", seed).unwrap());
    w.build(|w| Mixer::load(&cfg, &w.pp("head.blocks.0.temporal")))
        .unwrap()
}

fn tokens(rng: &mut SplitMix64, n: usize, dm: usize) -> Matrix {
    Matrix::from_fn(n, dm, |_, _| rng.uniform() as f32)
}

fn permute_rows(x: &Matrix, perm: &[usize]) -> Matrix {
    Matrix::from_fn(x.rows(), x.cols(), |i, j| x.at(perm[i], j))
}

fn run(m: &Mixer, steps: &[Matrix]) -> (Vec<Matrix>, MixerState) {
    let mut s = m.new_state();
    let mut p = Pending::new();
    let outs = steps
        .iter()
        .map(|x| m.step(x, &mut s, &mut p).unwrap())
        .collect();
    (outs, s)
}

#[test]
fn evaluations_do_not_advance_and_the_last_one_commits() {
    let mut rng = SplitMix64::new(1);
    for kind in ALL {
        let m = mixer(kind, 16, 4, 2);
        let warm: Vec<Matrix> = (0..3).map(|_| tokens(&mut rng, 6, 16)).collect();
        let (_, mut state) = run(&m, &warm);
        let before = state.clone();
        let (xa, xb) = (tokens(&mut rng, 6, 16), tokens(&mut rng, 6, 16));
        let mut p = Pending::new();
        // K evaluations from the same W_t: each sees W_t, not its predecessor's W'.
        let first = m.forward(&xb, &state, &mut p).unwrap();
        let _ = m.forward(&xa, &state, &mut p).unwrap();
        let again = m.forward(&xb, &state, &mut p).unwrap();
        assert_eq!(first, again, "{kind}: evaluation changed the state");
        assert_eq!(state, before);
        state.commit(&mut p).unwrap();
        // Committing the last evaluation equals stepping with it alone.
        let mut direct = before.clone();
        m.step(&xb, &mut direct, &mut Pending::new()).unwrap();
        assert_eq!(state, direct, "{kind}");
        assert_eq!(state.steps(), 4);
        assert!(state.commit(&mut p).is_err(), "{kind}: committed twice");
    }
}

#[test]
fn tokens_within_a_step_are_a_set_for_ttt_and_kv() {
    let mut rng = SplitMix64::new(3);
    let perm = [4, 2, 0, 5, 1, 3];
    for kind in [
        MixerKind::TttMlp,
        MixerKind::TttLinear,
        MixerKind::KvAttention,
    ] {
        let m = mixer(kind, 16, 2, 4);
        let (_, state) = run(&m, &[tokens(&mut rng, 6, 16), tokens(&mut rng, 6, 16)]);
        let x = tokens(&mut rng, 6, 16);
        let probe = tokens(&mut rng, 6, 16);
        let (mut s1, mut s2) = (state.clone(), state.clone());
        let mut p = Pending::new();
        let o1 = m.step(&x, &mut s1, &mut p).unwrap();
        let o2 = m.step(&permute_rows(&x, &perm), &mut s2, &mut p).unwrap();
        let err = permute_rows(&o1, &perm).max_abs_diff(&o2).unwrap();
        assert!(err < 1e-5, "{kind}: outputs not permuted ({err})");
        for (a, b) in s1.tensors().iter().zip(s2.tensors()) {
            let d = a
                .data
                .iter()
                .zip(&b.data)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(d < 1e-6, "{kind}: next state depends on token order ({d})");
        }
        let n1 = m.step(&probe, &mut s1, &mut p).unwrap();
        let n2 = m.step(&probe, &mut s2, &mut p).unwrap();
        assert!(n1.max_abs_diff(&n2).unwrap() < 1e-5, "{kind}");
    }
}

#[test]
fn gdn_is_ordered_within_a_step() {
    // The delta rule runs over the step's tokens in order (docs/model.md), so permuting
    // them changes the next state: the contrast to TTT's one-mini-batch-per-step update.
    let mut rng = SplitMix64::new(5);
    let m = mixer(MixerKind::Gdn, 16, 2, 6);
    let x = tokens(&mut rng, 6, 16);
    let (_, s1) = run(&m, std::slice::from_ref(&x));
    let (_, s2) = run(&m, &[permute_rows(&x, &[5, 4, 3, 2, 1, 0])]);
    let d = s1.tensors()[0]
        .data
        .iter()
        .zip(&s2.tensors()[0].data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(d > 1e-4, "{d}");
}

#[test]
fn swapping_two_steps_changes_the_result() {
    let mut rng = SplitMix64::new(7);
    for kind in [MixerKind::TttMlp, MixerKind::TttLinear, MixerKind::Gdn] {
        let m = mixer(kind, 16, 4, 8);
        let (a, b, c) = (
            tokens(&mut rng, 5, 16),
            tokens(&mut rng, 5, 16),
            tokens(&mut rng, 5, 16),
        );
        let (o1, _) = run(&m, &[a.clone(), b.clone(), c.clone()]);
        let (o2, _) = run(&m, &[b, a, c]);
        let d = o1[2].max_abs_diff(&o2[2]).unwrap();
        assert!(d > 1e-5, "{kind}: order of steps did not matter ({d})");
    }
    // KV attention has no positional encoding: the last step sees earlier steps as a
    // set, but the swapped steps themselves see different pasts.
    let m = mixer(MixerKind::KvAttention, 16, 4, 8);
    let (a, b, c) = (
        tokens(&mut rng, 5, 16),
        tokens(&mut rng, 5, 16),
        tokens(&mut rng, 5, 16),
    );
    let (o1, _) = run(&m, &[a.clone(), b.clone(), c.clone()]);
    let (o2, _) = run(&m, &[b, a, c]);
    assert!(o1[2].max_abs_diff(&o2[2]).unwrap() < 1e-5);
    assert!(o1[1].max_abs_diff(&o2[0]).unwrap() > 1e-5);
}

#[test]
fn ttt_state_changes_and_reset_returns_to_w0() {
    let mut rng = SplitMix64::new(9);
    for kind in ALL {
        let m = mixer(kind, 16, 4, 10);
        let fresh = m.new_state();
        let (_, mut s) = run(&m, &[tokens(&mut rng, 4, 16), tokens(&mut rng, 4, 16)]);
        if kind != MixerKind::None {
            assert_ne!(s, fresh, "{kind}: state did not advance");
        }
        m.reset(&mut s).unwrap();
        assert_eq!(s.steps(), 0);
        assert_eq!(s.shapes(), fresh.shapes(), "{kind}");
        assert_eq!(s.tensors(), fresh.tensors(), "{kind}");
        assert_eq!(s.kv().map(|k| k.len()), fresh.kv().map(|k| k.len()));
    }
}

#[test]
fn snapshot_restore_gives_bit_identical_next_outputs() {
    let mut rng = SplitMix64::new(11);
    let layers: Vec<Mixer> = ALL
        .iter()
        .enumerate()
        .map(|(i, &k)| mixer(k, 16, 4, 20 + i as u64))
        .collect();
    let mut state = FastWeightState::new(layers.iter().map(|m| m.new_state()).collect());
    let mut p = Pending::new();
    for _ in 0..5 {
        let x = tokens(&mut rng, 7, 16);
        for (m, s) in layers.iter().zip(&mut state.layers) {
            m.step(&x, s, &mut p).unwrap();
        }
    }
    let bytes = state.snapshot();
    let next = tokens(&mut rng, 7, 16);
    let want: Vec<Matrix> = layers
        .iter()
        .zip(&mut state.layers)
        .map(|(m, s)| m.step(&next, s, &mut p).unwrap())
        .collect();
    let mut restored = FastWeightState::new(layers.iter().map(|m| m.new_state()).collect());
    restored.restore(&bytes).unwrap();
    assert_eq!(restored.layers[3].kv().unwrap().len(), 35);
    for ((m, s), w) in layers.iter().zip(&mut restored.layers).zip(&want) {
        let got = m.step(&next, s, &mut p).unwrap();
        assert!(
            got.data()
                .iter()
                .zip(w.data())
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{}",
            m.kind()
        );
    }
    assert_eq!(restored, state);
    assert_eq!(restored.snapshot(), state.snapshot());
}

#[test]
fn restore_refuses_foreign_or_broken_snapshots() {
    let small = mixer(MixerKind::TttMlp, 8, 2, 1);
    let big = mixer(MixerKind::TttMlp, 16, 2, 1);
    let lin = mixer(MixerKind::TttLinear, 8, 2, 1);
    let snap = FastWeightState::new(vec![small.new_state()]).snapshot();

    let mut other = FastWeightState::new(vec![big.new_state()]);
    let untouched = other.clone();
    let err = other.restore(&snap).unwrap_err().to_string();
    assert!(
        err.contains("[2, 4, 16]") && err.contains("[2, 8, 32]"),
        "{err}"
    );
    assert_eq!(other, untouched);

    let err = FastWeightState::new(vec![lin.new_state()])
        .restore(&snap)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("ttt_mlp") && err.contains("ttt_linear"),
        "{err}"
    );

    let mut two = FastWeightState::new(vec![small.new_state(), small.new_state()]);
    assert!(matches!(two.restore(&snap), Err(Error::State(_))));

    let mut same = FastWeightState::new(vec![small.new_state()]);
    assert!(matches!(
        same.restore(&snap[..snap.len() - 3]),
        Err(Error::State(_))
    ));
    let mut bad = snap.clone();
    bad[0] = b'X';
    assert!(same.restore(&bad).is_err());
    let mut extra = snap.clone();
    extra.push(0);
    assert!(same.restore(&extra).is_err());
    same.restore(&snap).unwrap();

    // A KV snapshot with another head width is refused; any cache length is accepted.
    let kv8 = mixer(MixerKind::KvAttention, 8, 2, 1);
    let kv16 = mixer(MixerKind::KvAttention, 16, 2, 1);
    let mut s = kv8.new_state();
    kv8.step(&Matrix::zeros(3, 8), &mut s, &mut Pending::new())
        .unwrap();
    let snap = FastWeightState::new(vec![s]).snapshot();
    assert!(
        FastWeightState::new(vec![kv16.new_state()])
            .restore(&snap)
            .is_err()
    );
    let mut ok = FastWeightState::new(vec![kv8.new_state()]);
    ok.restore(&snap).unwrap();
    assert_eq!(ok.layers[0].kv().unwrap().len(), 3);
}

#[test]
fn bad_shapes_and_foreign_states_are_errors() {
    for kind in ALL {
        let m = mixer(kind, 16, 4, 3);
        let s = m.new_state();
        let mut p = Pending::new();
        for bad in [Matrix::zeros(3, 12), Matrix::zeros(0, 16)] {
            match m.forward(&bad, &s, &mut p) {
                Err(Error::Shape { got, .. }) => {
                    assert!(got.contains(&format!("{:?}", bad.shape())))
                }
                other => panic!("{kind}: {:?}", other.map(|o| o.shape())),
            }
        }
        let wrong_kind = if kind == MixerKind::Gdn {
            MixerKind::TttMlp
        } else {
            MixerKind::Gdn
        };
        let foreign = mixer(wrong_kind, 16, 4, 3).new_state();
        assert!(
            matches!(
                m.forward(&Matrix::zeros(2, 16), &foreign, &mut p),
                Err(Error::State(_))
            ),
            "{kind}"
        );
        let mut f2 = foreign.clone();
        assert!(m.reset(&mut f2).is_err());
        // A state of the right kind but another size.
        if kind != MixerKind::None {
            let other = mixer(kind, 32, 4, 3).new_state();
            assert!(
                m.forward(&Matrix::zeros(2, 16), &other, &mut p).is_err(),
                "{kind}"
            );
        }
    }
    let mut p = Pending::new();
    let m = mixer(MixerKind::TttLinear, 16, 4, 3);
    let mut s = m.new_state();
    assert!(s.commit(&mut p).is_err(), "empty pending");
    let g = mixer(MixerKind::Gdn, 16, 4, 3);
    g.forward(&Matrix::zeros(2, 16), &g.new_state(), &mut p)
        .unwrap();
    assert!(
        matches!(s.commit(&mut p), Err(Error::State(_))),
        "gdn pending into ttt state"
    );
    assert!(
        MixerConfig::new(MixerKind::TttMlp, 10, 4)
            .head_dim()
            .is_err()
    );
}

#[test]
fn loading_reports_every_problem_at_once() {
    let cfg = MixerConfig::new(MixerKind::TttMlp, 8, 2);
    let mut src = random_mixer_weights(&cfg, "t", 1).unwrap();
    assert!(src.remove("t.W1_0"));
    assert!(src.remove("t.g_proj.weight"));
    src.insert("t.o_proj.weight", &[8, 4], vec![0.0; 32])
        .unwrap();
    src.insert("t.b2_0", &[2, 4], vec![f32::INFINITY; 8])
        .unwrap();
    let w = Weights::new(src);
    let err = w.build(|w| Mixer::load(&cfg, &w.pp("t"))).unwrap_err();
    let Error::Weights(issues) = &err else {
        panic!("{err}")
    };
    let names: Vec<&str> = issues
        .0
        .iter()
        .map(|i| match i {
            LoadIssue::Missing { name, .. }
            | LoadIssue::WrongShape { name, .. }
            | LoadIssue::WrongDtype { name, .. }
            | LoadIssue::NonFinite { name, .. } => name.as_str(),
        })
        .collect();
    assert_eq!(names.len(), 4, "{err}");
    for n in ["t.W1_0", "t.g_proj.weight", "t.o_proj.weight", "t.b2_0"] {
        assert!(names.contains(&n), "{n} not reported in {err}");
    }
}

#[test]
fn loads_from_a_safetensors_file_by_state_dict_name() {
    let cfg = MixerConfig::new(MixerKind::TttLinear, 8, 2);
    let prefix = "head.blocks.1.temporal";
    let src = random_mixer_weights(&cfg, prefix, 4).unwrap();
    let from_map = Weights::new(src.clone())
        .build(|w| Mixer::load(&cfg, &w.pp(prefix)))
        .unwrap();
    // Write the same tensors to a file.
    use ttt_core::WeightSource;
    let names = src.names();
    let bufs: Vec<(String, Vec<usize>, Vec<u8>)> = names
        .iter()
        .map(|n| match src.fetch(n).unwrap() {
            ttt_core::weights::Fetched::F32 { shape, data } => (
                n.clone(),
                shape,
                data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            other => panic!("{other:?}"),
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bufs
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let path =
        std::env::temp_dir().join(format!("ttt-core-mix-{}.safetensors", std::process::id()));
    safetensors::serialize_to_file(views, None, &path).unwrap();
    let file = ttt_core::SafetensorsFile::open(&path).unwrap();
    let from_file = Weights::new(file)
        .build(|w| Mixer::load(&cfg, &w.pp(prefix)))
        .unwrap();
    std::fs::remove_file(&path).unwrap();
    let x = Matrix::from_fn(5, 8, |i, j| ((i * 8 + j) as f32 * 0.3).sin());
    let mut p = Pending::new();
    let a = from_map.forward(&x, &from_map.new_state(), &mut p).unwrap();
    let b = from_file
        .forward(&x, &from_file.new_state(), &mut p)
        .unwrap();
    assert_eq!(a, b);
}
