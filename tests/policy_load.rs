#![allow(clippy::unwrap_used)]
//! Checkpoint loading errors (docs/design.md §5): each broken file gives its own error, all
//! mismatches in one message; and the engine API on a good file (step, context-only
//! steps, reset, snapshot/restore, observation errors).

use std::path::{Path, PathBuf};

use robottt::checkpoint::{Metadata, Normalization, random_tensors, write_checkpoint};
use robottt::{Error, Frame, MixerKind, Observation, Policy, PolicyConfig, TensorRef};

fn tiny(mixer: MixerKind) -> PolicyConfig {
    PolicyConfig {
        d_model: 32,
        n_heads: 2,
        horizon: 4,
        image_size: 16,
        max_lang_tokens: 8,
        mixer,
        ..PolicyConfig::default()
    }
}

fn meta(cfg: &PolicyConfig) -> Metadata {
    Metadata {
        config: cfg.clone(),
        normalization: Normalization::identity(cfg),
        camera_names: vec!["top".into()],
        instruction: None,
    }
}

struct TempDir(PathBuf);
impl TempDir {
    fn new(tag: &str) -> Self {
        let p = std::env::temp_dir().join(format!("robottt-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
    fn file(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn load_err(path: &Path) -> Error {
    match Policy::load(path) {
        Ok(_) => panic!("{} loaded", path.display()),
        Err(e) => e,
    }
}

#[test]
fn broken_checkpoints_give_their_errors_all_at_once() {
    let dir = TempDir::new("load");
    let cfg = tiny(MixerKind::TttMlp);
    let good = random_tensors(&cfg, 1).unwrap();
    let p = dir.file("good.safetensors");
    write_checkpoint(&p, &good, &meta(&cfg)).unwrap();
    Policy::load(&p).unwrap();

    // Missing tensor + wrong shape + NaN + an unexpected extra: one error naming all.
    let mut t = good.clone();
    t.retain(|(n, _, _)| n != "head.registers");
    for (n, s, d) in t.iter_mut() {
        if n == "vl.cam_pos" {
            *s = vec![2, 32];
            *d = vec![0.0; 64];
        }
        if n == "head.blocks.1.temporal.W1_0" {
            d[3] = f32::NAN;
            d[5] = f32::INFINITY;
        }
    }
    t.push(("head.blocks.7.gate_alpha".into(), vec![32], vec![0.1; 32]));
    let p = dir.file("broken.safetensors");
    write_checkpoint(&p, &t, &meta(&cfg)).unwrap();
    let e = load_err(&p);
    assert!(matches!(e, Error::Checkpoint { .. }), "{e}");
    let msg = e.to_string();
    for needle in [
        "4 problem(s)",
        "missing tensor `head.registers`",
        "`vl.cam_pos` has shape [2, 32], expected [1, 32]",
        "`head.blocks.1.temporal.W1_0` holds 2 NaN/Inf",
        "unexpected tensor `head.blocks.7.gate_alpha`",
    ] {
        assert!(msg.contains(needle), "`{needle}` not in: {msg}");
    }

    // A checkpoint of another mixer: every tensor of the difference is named.
    let other = random_tensors(&tiny(MixerKind::Gdn), 1).unwrap();
    let p = dir.file("mixer.safetensors");
    write_checkpoint(&p, &other, &meta(&cfg)).unwrap();
    let msg = load_err(&p).to_string();
    assert!(
        msg.contains("missing tensor `head.blocks.0.temporal.W1_0`"),
        "{msg}"
    );
    assert!(
        msg.contains("unexpected tensor `head.blocks.1.temporal.A_log`"),
        "{msg}"
    );

    // Bad format version: its own clear error, before anything else.
    let mut m = meta(&cfg).to_strings().unwrap();
    m.insert("robottt.format_version".into(), "2".into());
    let p = dir.file("version.safetensors");
    std::fs::write(
        &p,
        safetensors::serialize(Vec::<(&str, Raw)>::new(), Some(m)).unwrap(),
    )
    .unwrap();
    let e = load_err(&p);
    assert!(matches!(e, Error::FormatVersion { .. }), "{e}");
    assert!(e.to_string().contains("\"2\"") && e.to_string().contains("reads version 1"));

    // Bad metadata: every problem in one error.
    let mut m = meta(&cfg).to_strings().unwrap();
    m.insert(
        "robottt.config".into(),
        r#"{"d_model": 30, "n_heads": 4}"#.into(),
    );
    m.remove("robottt.camera_names");
    let p = dir.file("meta.safetensors");
    std::fs::write(
        &p,
        safetensors::serialize(Vec::<(&str, Raw)>::new(), Some(m)).unwrap(),
    )
    .unwrap();
    let msg = load_err(&p).to_string();
    assert!(
        msg.contains("divisible by n_heads") && msg.contains("camera_names"),
        "{msg}"
    );

    // Not a safetensors file / no file.
    let p = dir.file("junk.safetensors");
    std::fs::write(&p, b"not a checkpoint").unwrap();
    assert!(matches!(load_err(&p), Error::CheckpointFile { .. }));
    assert!(matches!(
        load_err(&dir.file("nope")),
        Error::CheckpointFile { .. }
    ));
}

/// An empty tensor list needs a View type.
struct Raw;
impl safetensors::View for Raw {
    fn dtype(&self) -> safetensors::Dtype {
        safetensors::Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &[]
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&[])
    }
    fn data_len(&self) -> usize {
        0
    }
}

fn obs<'a>(cfg: &PolicyConfig, img: &'a [u8], q: &'a [f32], first: bool) -> Observation<'a> {
    Observation {
        images: TensorRef::new(img, &[cfg.n_cams, cfg.image_size, cfg.image_size, 3]),
        state: TensorRef::vector(q),
        instruction: "pick",
        is_first: first,
        noise: None,
    }
}

#[test]
// One scenario read top to bottom (tests and benches are exempt from the length bound).
#[allow(clippy::too_many_lines)]
fn steps_snapshots_and_observation_errors() {
    let dir = TempDir::new("api");
    for mixer in [
        MixerKind::TttLinear,
        MixerKind::KvAttention,
        MixerKind::None,
    ] {
        let cfg = PolicyConfig {
            hist_frames: if mixer == MixerKind::None { 1 } else { 0 },
            ..tiny(mixer)
        };
        let p = dir.file(&format!("{mixer}.safetensors"));
        robottt::checkpoint::random_checkpoint(&p, &cfg, 3).unwrap();
        let mut pol = Policy::load(&p).unwrap();
        let imgs: Vec<Vec<u8>> = (0..6)
            .map(|t| {
                (0..cfg.frame_len())
                    .map(|i| ((i * 7 + t * 13) % 256) as u8)
                    .collect()
            })
            .collect();
        let q: Vec<f32> = (0..cfg.state_dim).map(|i| i as f32 * 0.1).collect();
        pol.set_seed(5);
        let a0 = pol.step(&obs(&cfg, &imgs[0], &q, true)).unwrap();
        assert_eq!(a0.values.len(), cfg.horizon * cfg.action_dim);
        pol.observe_context(&Frame {
            images: TensorRef::new(&imgs[1], &[1, cfg.image_size, cfg.image_size, 3]),
            instruction: "pick",
            is_first: false,
        })
        .unwrap();
        assert_eq!(pol.context_len(), 2);
        let snap = pol.state();
        let mut after = Vec::new();
        for img in &imgs[2..5] {
            after.push(pol.step(&obs(&cfg, img, &q, false)).unwrap());
        }
        assert_eq!(pol.context_len(), 5);
        // Restore and replay with the same noise seed: the same actions.
        pol.restore(&snap).unwrap();
        assert_eq!(pol.context_len(), 2);
        pol.set_seed(5);
        let _ = pol.step(&obs(&cfg, &imgs[0], &q, true)).unwrap(); // consume the first draw
        pol.restore(&snap).unwrap();
        let replay: Vec<_> = imgs[2..5]
            .iter()
            .map(|img| pol.step(&obs(&cfg, img, &q, false)).unwrap())
            .collect();
        assert_eq!(replay, after);
        // The memory matters (except for `none` without history).
        pol.reset().unwrap();
        assert_eq!(pol.context_len(), 0);
        pol.set_seed(5);
        let _ = pol.step(&obs(&cfg, &imgs[0], &q, true)).unwrap();
        let fresh = pol.step(&obs(&cfg, &imgs[2], &q, false)).unwrap();
        assert_ne!(fresh, after[0], "{mixer}: the context step left no trace");

        // Observation errors name the field and shapes, and leave the state alone.
        let before = pol.state();
        let small = vec![0u8; 10];
        let e = pol
            .step(&Observation {
                images: TensorRef::new(&small, &[1, 10]),
                ..obs(&cfg, &imgs[0], &q, false)
            })
            .unwrap_err();
        assert!(
            matches!(
                e,
                Error::Observation {
                    field: "images",
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("[1, 10]") && e.to_string().contains("[1, 16, 16, 3]"));
        let bad_q = vec![0.0f32; cfg.state_dim + 1];
        let e = pol.step(&obs(&cfg, &imgs[0], &bad_q, false)).unwrap_err();
        assert!(
            e.to_string().contains("state") && e.to_string().contains("[15]"),
            "{e}"
        );
        let mut nan_q = q.clone();
        nan_q[2] = f32::NAN;
        let e = pol.step(&obs(&cfg, &imgs[0], &nan_q, false)).unwrap_err();
        assert!(e.to_string().contains("1 NaN/Inf"), "{e}");
        let noise = vec![0.0f32; 3];
        let e = pol
            .step(&Observation {
                noise: Some(TensorRef::new(&noise, &[3])),
                ..obs(&cfg, &imgs[0], &q, false)
            })
            .unwrap_err();
        assert!(
            matches!(e, Error::Observation { field: "noise", .. }),
            "{e}"
        );
        assert_eq!(pol.state(), before);

        // Snapshots of another shape or corrupt ones are refused.
        assert!(matches!(pol.restore(&before[..20]), Err(Error::State(_))));
        assert!(matches!(
            pol.restore(b"garbage!garbage!"),
            Err(Error::State(_))
        ));
    }
    // Another mixer's snapshot is refused.
    let a = Policy::load(dir.file("ttt_linear.safetensors")).unwrap();
    let mut b = Policy::load(dir.file("kv_attention.safetensors")).unwrap();
    let e = b.restore(&a.state()).unwrap_err();
    assert!(matches!(e, Error::State(_)), "{e}");
}

/// Fuzzing regression (docs/reliability.md, "Fuzzing"): a header whose config asks for
/// huge sizes is refused from the metadata and the stored shapes, before anything of the
/// config's size is allocated (it used to allocate zero placeholders of the config's
/// shapes for every missing tensor: 768 GiB for `d_model = 2^32`).
#[test]
fn huge_configs_are_refused_before_allocating() {
    let dir = TempDir::new("huge");
    let cfg = tiny(MixerKind::KvAttention);
    let tensors = random_tensors(&cfg, 1).unwrap();
    let with = |c: PolicyConfig, name: &str| -> String {
        let mut m = meta(&cfg);
        m.config = c;
        let p = dir.file(name);
        write_checkpoint(&p, &tensors, &m).unwrap();
        let started = std::time::Instant::now();
        let msg = load_err(&p).to_string();
        assert!(started.elapsed().as_secs() < 5, "{msg}");
        msg
    };
    // Over the bound: named, whatever the tensors.
    let msg = with(
        PolicyConfig {
            d_model: 1 << 32,
            num_inference_steps: 1 << 40,
            vl_layers: usize::MAX,
            ..cfg.clone()
        },
        "over.safetensors",
    );
    for needle in [
        "d_model must be at most 8192",
        "num_inference_steps must be at most 1024",
        "vl_layers must be at most 128",
    ] {
        assert!(msg.contains(needle), "`{needle}` not in: {msg}");
    }
    // Within the bounds but far larger than the file: every tensor is named misshapen
    // (4 GiB of placeholders for each FFN weight before).
    let msg = with(
        PolicyConfig {
            d_model: 4096,
            mlp_ratio: 64,
            ..cfg.clone()
        },
        "large.safetensors",
    );
    assert!(
        msg.contains("`vl.layers.0.ffn.fc1.weight` has shape [64, 32], expected [262144, 4096]")
            || msg.contains("expected [262144, 4096]"),
        "{msg}"
    );
}

/// Fuzzing regression (docs/reliability.md): a snapshot's step counters are whatever
/// the file says; a step after restoring `u64::MAX` used to overflow them (a panic in a
/// debug build). They saturate now.
#[test]
fn a_restored_step_count_of_u64_max_saturates() {
    let cfg = tiny(MixerKind::TttLinear);
    let mut p = robottt::checkpoint::random_policy(&cfg, 3).unwrap();
    let images = vec![0u8; cfg.frame_len()];
    let state = vec![0.0f32; cfg.state_dim];
    let obs = Observation {
        images: TensorRef::new(&images, &[cfg.n_cams, cfg.image_size, cfg.image_size, 3]),
        state: TensorRef::vector(&state),
        instruction: "go",
        is_first: false,
        noise: None,
    };
    p.step(&obs).unwrap();
    let mut snap = p.state();
    // Policy steps: after the magic (8 bytes) and the version (4).
    snap[12..20].copy_from_slice(&u64::MAX.to_le_bytes());
    p.restore(&snap).unwrap();
    p.step(&obs).unwrap();
    assert_eq!(p.context_len(), u64::MAX);
}
