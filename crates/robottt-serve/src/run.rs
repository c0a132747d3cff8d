//! The daemon wired to iceoryx2: the three services of `robottt/<robot>/...`, one
//! WaitSet that sleeps until an observation or a control request arrives (or the next
//! stats line is due), and iceoryx2's own SIGINT/SIGTERM handling
//! (`SignalHandlingMode::HandleTerminationRequests`, the WaitSet's default): a signal
//! ends the wait with `TerminationRequest`, the loop finishes the log and returns.
//!
//! Before each sleep the loop first polls the observation subscriber and the control
//! server for up to `--spin-us` (robot-io's `spin_poll`): on a VM a vCPU that halted in
//! the WaitSet takes on the order of 100 µs to wake, so an observation that comes within
//! the spin is served without that wake-up. The spin keeps this core busy (yielding it
//! to other tasks) for up to the budget after every answer; `--spin-us 0` sleeps at
//! once, as before.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder, ipc};
use iceoryx2::waitset::WaitSetRunResult;
use robot_io::clock::Clock;
use robot_io::guard::ActionGuard;
use robot_io::log::{Continuation, EpisodeMeta};
use robot_io::robot::{ActionLayout, RobotModel};
use robot_io::service::{
    ActionSender, ControlServer, ObservationReceiver, ServiceNames, cleanup_stale_nodes,
    create_node, spin_poll,
};

use crate::config::{PolicyChoice, ServeConfig};
use crate::daemon::Daemon;
use crate::engine::{Engine, Images, Shape};
use crate::error::{Error, Result};
use crate::logger::{LogTarget, Logger, run_name};
use crate::openpi::server::{Factory, Server};
use crate::openpi::{CameraMap, OpenpiConfig, ServerInfo, YAM_READY_POSE, metadata};
use crate::resume::ResumeWriter;
use crate::stats::fmt_ns;
use robot_io::clock::SystemMonotonic;

pub use crate::openpi::server::Report;

/// What a daemon serves with, loaded once: the engine, the guard, the log metadata.
pub struct Loaded {
    /// The policy (or the null policy).
    pub engine: Engine,
    /// URDF limits and step limits.
    pub guard: ActionGuard,
    /// Every episode file's metadata (its seed and instruction per episode).
    pub meta: EpisodeMeta,
}

/// Loads the policy (or the null policy) and the URDF limits.
pub fn load(cfg: &ServeConfig) -> Result<Loaded> {
    let model = RobotModel::from_urdf_file(&cfg.urdf)
        .map_err(|e| Error::Config(format!("robot model {}: {e}", cfg.urdf.display())))?;
    let layout = ActionLayout::yam_bimanual(&model).map_err(|e| {
        Error::Config(format!(
            "bimanual YAM action layout from {}: {e}",
            cfg.urdf.display()
        ))
    })?;
    let engine = match &cfg.policy {
        PolicyChoice::Checkpoint(p) => {
            let mut e = Engine::load(p, cfg.instruction.clone(), cfg.seed)?;
            e.set_state_decay(cfg.state_decay)?;
            e.set_threads(cfg.threads)?;
            e
        }
        PolicyChoice::Null {
            n_cams,
            image_size,
            state_dim,
            horizon,
        } => Engine::null(Shape {
            spec: robot_io::payload::ObservationSpec {
                state_dim: *state_dim,
                n_cams: *n_cams,
                height: *image_size,
                width: *image_size,
            },
            horizon: *horizon as usize,
            action_dim: layout.len(),
            camera_names: (0..*n_cams).map(|i| format!("cam{i}")).collect(),
        }),
    };
    let max_step = layout
        .dims
        .iter()
        .map(|d| match d {
            robot_io::robot::ActionDim::Joint(_) => cfg.max_velocity,
            robot_io::robot::ActionDim::Gripper(_) => cfg.max_gripper_step,
        })
        .collect();
    let guard = ActionGuard::new(layout, max_step)?;
    let shape = engine.shape();
    let meta = EpisodeMeta {
        robot: cfg.robot.clone(),
        task: cfg.task.clone(),
        instruction: engine.instruction().to_owned(),
        seed: cfg.seed,
        fps: cfg.fps,
        camera_names: shape.camera_names.clone(),
        image_height: shape.spec.height,
        image_width: shape.spec.width,
        state_dim: shape.spec.state_dim,
        action_dim: shape.action_dim as u32,
        action_horizon: shape.horizon as u32,
        continues: None,
    };
    Ok(Loaded {
        engine,
        guard,
        meta,
    })
}

/// The iceoryx2 path's daemon over `loaded`, with its log thread.
pub fn daemon<C: Clock>(cfg: &ServeConfig, loaded: Loaded, clock: C) -> Result<Daemon<C>> {
    Ok(daemon_and_report(cfg, loaded, clock)?.0)
}

/// [`daemon`], with crash-resume set up when `cfg.state_dir` is given: the state a killed
/// daemon left there restored, its episode log recovered in place, the continuation's
/// file linked to it; returns the lines that say so.
pub fn daemon_and_report<C: Clock>(
    cfg: &ServeConfig,
    loaded: Loaded,
    clock: C,
) -> Result<(Daemon<C>, Vec<String>)> {
    let mut lines = Vec::new();
    let resume = match &cfg.state_dir {
        Some(dir) => Some(ResumeWriter::open(cfg, dir)?),
        None => None,
    };
    let logger = match &cfg.log_dir {
        Some(dir) => Some(Logger::start(
            LogTarget {
                dir: dir.clone(),
                run: run_name(&cfg.robot),
                meta: loaded.meta,
                part_steps: cfg.log_part_steps,
            },
            cfg.log_queue,
        )?),
        None => None,
    };
    if let (Some(logger), Some((_, Some(prev)))) = (&logger, &resume) {
        let d = &prev.daemon;
        if let (Some(dir), Some(name)) = (&cfg.log_dir, &d.log_file) {
            let crashed = dir.join(name);
            if crashed.is_file() {
                lines.push(recover_in_place(&crashed)?);
            }
            logger.continues(
                d.episode,
                Continuation {
                    file: name.clone(),
                    from_step: d.episode_steps,
                },
            );
        }
    }
    let mut daemon = Daemon::new(loaded.engine, loaded.guard, clock, cfg.stale_ns, logger)?;
    if let Some((writer, previous)) = resume {
        lines.push(daemon.enable_resume(writer, previous)?);
    }
    Ok((daemon, lines))
}

/// Rewrites a killed daemon's episode log as `recover` does (every complete step, a
/// closing record), through a temporary file renamed over it.
fn recover_in_place(path: &Path) -> Result<String> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".recovering");
    let tmp = PathBuf::from(tmp);
    let report = robot_io::log::recover(path, &tmp).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })?;
    std::fs::rename(&tmp, path).map_err(|e| Error::file("replace", path, e))?;
    Ok(format!(
        "recovered the killed run's episode log {}: {} steps kept{}",
        path.display(),
        report.steps,
        report
            .problem
            .map_or(String::new(), |p| format!(" (it ended early: {p})"))
    ))
}

/// Loads the policy (or the null policy), the URDF limits and the log thread.
pub fn build<C: Clock>(cfg: &ServeConfig, clock: C) -> Result<Daemon<C>> {
    daemon(cfg, load(cfg)?, clock)
}

/// Starts the openpi endpoint over a copy of `loaded`'s policy (its sessions copy it
/// again, one per connection) after checking the camera map and the reset pose.
pub fn openpi_server(
    cfg: &ServeConfig,
    o: &OpenpiConfig,
    loaded: &Loaded,
    report: Report,
) -> Result<Server<SystemMonotonic>> {
    let shape = loaded.engine.shape();
    let map = CameraMap::new(&o.cameras, &o.ignore_cameras, &shape.camera_names)?;
    let layout = loaded.guard.layout();
    let reset_pose = o
        .reset_pose
        .clone()
        .unwrap_or_else(|| YAM_READY_POSE.to_vec());
    if reset_pose.len() != layout.len() {
        return Err(Error::Config(format!(
            "openpi_reset_pose has {} values, the action layout {}",
            reset_pose.len(),
            layout.len()
        )));
    }
    if let Some(i) =
        (0..layout.len()).find(|&i| !(layout.lower[i]..=layout.upper[i]).contains(&reset_pose[i]))
    {
        return Err(Error::Config(format!(
            "openpi_reset_pose: {} = {} is outside its limits [{}, {}]",
            layout.name(i),
            reset_pose[i],
            layout.lower[i],
            layout.upper[i]
        )));
    }
    let info = ServerInfo {
        robot: cfg.robot.clone(),
        fps: cfg.fps,
        policy: loaded.engine.kind(),
        format_version: matches!(cfg.policy, PolicyChoice::Checkpoint(_))
            .then_some(robottt::checkpoint::FORMAT_VERSION),
        instruction: loaded.engine.instruction().to_owned(),
        max_connections: o.max_connections,
        reset_pose,
    };
    let factory = Factory {
        template: loaded.engine.fork()?,
        guard: loaded.guard.clone(),
        clock: SystemMonotonic,
        metadata: metadata(&info, &shape, &map),
        instruction: info.instruction.clone(),
        log: cfg.log_dir.as_ref().map(|dir| {
            (
                LogTarget {
                    dir: dir.clone(),
                    run: run_name(&cfg.robot),
                    meta: loaded.meta.clone(),
                    part_steps: cfg.log_part_steps,
                },
                cfg.log_queue,
            )
        }),
        map: Arc::new(map),
    };
    let describe = factory.map.describe(&shape.camera_names);
    let server = Server::start(o, factory, Arc::clone(&report))?;
    let addr = server.local_addr();
    report(&format!(
        "openpi: listening on ws://{addr} (max {} connection(s); cameras {describe}){}",
        o.max_connections,
        if addr.ip().is_loopback() {
            ""
        } else {
            "; not loopback: any host that reaches it can drive the robot"
        }
    ));
    Ok(server)
}

/// The one-line stats report.
pub fn stats_line<C: Clock>(d: &mut Daemon<C>) -> String {
    let (written, dropped) = d.log_counts();
    let ep = d.episode();
    let c = d.counters();
    let lat = match c.latency.quantiles([0.5, 0.99]) {
        Some([p50, p99]) => format!("p50={} p99={}", fmt_ns(p50), fmt_ns(p99)),
        None => "p50=- p99=-".into(),
    };
    let breakdown = c.holds_breakdown();
    format!(
        "steps={} ctx={} {lat} holds={}{} clamped={} publish_errors={} episode={ep} \
         log_written={written} log_drops={dropped}",
        c.steps,
        c.context_steps,
        c.holds(),
        if breakdown.is_empty() {
            String::new()
        } else {
            format!(" ({breakdown})")
        },
        c.clamped_steps,
        c.publish_errors,
    )
}

fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> Error {
    move |e| Error::Ipc {
        what,
        reason: format!("{e:?}"),
    }
}

/// The `ready` line: what is served, and where.
fn ready_line(cfg: &ServeConfig, shape: &Shape, names: &ServiceNames) -> String {
    format!(
        "ready: robot {} ({} policy), observations {} cameras {}x{} state_dim {}, chunks {}x{}, \
         spin {} us, services {}, {}, {}",
        cfg.robot,
        match &cfg.policy {
            PolicyChoice::Checkpoint(_) => "checkpoint",
            PolicyChoice::Null { .. } => "null",
        },
        shape.spec.n_cams,
        shape.spec.height,
        shape.spec.width,
        shape.spec.state_dim,
        shape.horizon,
        shape.action_dim,
        cfg.spin_ns / 1_000,
        names.observation,
        names.action,
        names.control,
    )
}

/// Serves the observations (up to a buffer's worth) and control requests waiting now
/// (each observation gets exactly one answer through `publish`), then reports the errors
/// they left. Returns whether observations are still waiting (the next wait must not sleep:
/// their wake-ups were dropped here).
fn drain<C: Clock>(
    daemon: &mut Daemon<C>,
    observations: &ObservationReceiver,
    control: &ControlServer,
    publish: &mut crate::daemon::Publish<'_>,
    report: &Report,
) -> bool {
    // Drop the wake-ups first, then take every sample: one that arrives after the
    // drain wakes the next wait.
    if let Err(e) = observations.listener().try_wait(|_| {}) {
        report(&format!("draining observation events: {e:?}"));
    }
    // One sample at a time (a subscriber may borrow only a few at once), looking behind
    // it: an acting observation with a newer one already waiting is answered `skipped`
    // instead of stepped, so a client faster than the policy gets an answer to every
    // observation and the step is on the newest (docs/serve.md "Flooding"). At most a
    // buffer's worth per drain, so control requests are served under a flood too.
    for _ in 0..robot_io::service::SUBSCRIBER_BUFFER {
        let sample = match observations.try_receive() {
            Ok(Some(sample)) => sample,
            Ok(None) => break,
            Err(e) => {
                report(&format!("receiving an observation: {e}"));
                break;
            }
        };
        let t_recv = daemon.clock().now_ns();
        let h = sample.user_header();
        // An error looking is taken as "nothing newer": the observation is stepped.
        let newer = observations.has_samples().unwrap_or(false);
        if newer && Daemon::<C>::skippable(h) {
            daemon.skip_observation(h, t_recv, publish);
        } else {
            daemon.handle_observation(h, Images::Packed(sample.payload()), t_recv, publish);
        }
    }
    if let Err(e) = control.serve_pending(|req| daemon.handle_control(req)) {
        report(&format!("control service: {e}"));
    }
    if let Some(e) = daemon.take_error() {
        report(&e);
    }
    if let Some(e) = daemon.logger().and_then(|l| l.counters().take_error()) {
        report(&format!(
            "episode log: {e} (log records are dropped, actions are not)"
        ));
    }
    observations.has_samples().unwrap_or(false)
}

/// Ends the episode under way when no observation came for `--idle-end-s` (a client that
/// died mid-episode), and says so.
fn end_if_idle<C: Clock>(
    daemon: &mut Daemon<C>,
    cfg: &ServeConfig,
    seen: &mut u64,
    last_obs: &mut u64,
    report: &Report,
) {
    let now = daemon.clock().now_ns();
    if daemon.counters().observations != *seen {
        *seen = daemon.counters().observations;
        *last_obs = now;
    } else if let Some(idle) = cfg.idle_end_ns
        && now.saturating_sub(*last_obs) >= idle
        && let Some((ep, steps)) = daemon.end_idle_episode()
    {
        report(&format!(
            "episode {ep} ended after {steps} steps: no observation for {:.1} s (its \
             client gone?); its log is finished, outcome unknown",
            idle as f64 / 1e9
        ));
    }
}

/// Serves until SIGINT/SIGTERM; `report` receives every line for stderr (from the
/// openpi endpoint's threads too).
pub fn serve(cfg: &ServeConfig, report: &Report) -> Result<()> {
    let clock = SystemMonotonic;
    let loaded = load(cfg)?;
    let openpi = match &cfg.openpi {
        Some(o) => Some(openpi_server(cfg, o, &loaded, Arc::clone(report))?),
        None => None,
    };
    let (mut daemon, resumed) = daemon_and_report(cfg, loaded, clock)?;
    for line in resumed {
        report(&line);
    }
    let cleaned = cleanup_stale_nodes()?;
    if cleaned > 0 {
        report(&format!(
            "removed the iceoryx2 resources of {cleaned} dead node(s)"
        ));
    }
    let node = create_node()?;
    let names = ServiceNames::new(&cfg.robot);
    let shape = daemon.shape().clone();
    let observations = ObservationReceiver::open(&node, &names.observation)?;
    let actions = ActionSender::open(&node, &names.action, shape.horizon * shape.action_dim)?;
    let control = ControlServer::open(&node, &names.control)?;
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ipc("creating the WaitSet"))?;
    let _obs_guard = waitset
        .attach_notification(observations.listener())
        .map_err(ipc("attaching the observation listener"))?;
    let _control_guard = waitset
        .attach_notification(control.listener())
        .map_err(ipc("attaching the control listener"))?;

    let stats_every = cfg.stats_every_s.map(|s| (s * 1e9) as u64);
    let mut last_obs = daemon.clock().now_ns();
    let mut seen = daemon.counters().observations;
    let mut next_stats = stats_every.map(|p| daemon.clock().now_ns().saturating_add(p));
    report(&ready_line(cfg, &shape, &names));

    let mut publish = |h: &robot_io::payload::ActionHeader, chunk: &[f32]| {
        actions.send(h, chunk).map(|_| ()).map_err(Error::from)
    };
    let mut more = false;
    loop {
        // Spin (bounded, and never past the next stats line), then sleep in the WaitSet.
        // If something came within the spin the WaitSet is only asked, without waiting,
        // whether a signal asked us to stop, so SIGTERM ends a busy stream too. A poll
        // error ends the spin; the receive below reports it.
        let until_stats = next_stats.map(|t| t.saturating_sub(daemon.clock().now_ns()));
        let spin_ns = until_stats.map_or(cfg.spin_ns, |d| d.min(cfg.spin_ns));
        let ready = more
            || spin_poll(daemon.clock(), spin_ns, || {
                Ok::<_, robot_io::Error>(
                    (observations.has_samples()? || control.has_pending()?).then_some(()),
                )
            })
            .unwrap_or(None)
            .is_some();
        // Wake for the next stats line, and for the idle end of an episode under way.
        let idle_at = cfg
            .idle_end_ns
            .filter(|_| daemon.episode_steps() > 0)
            .map(|n| last_obs.saturating_add(n));
        let wake_at = [next_stats, idle_at].into_iter().flatten().min();
        let timeout = match (ready, wake_at) {
            (true, _) => Duration::ZERO,
            (false, Some(t)) => Duration::from_nanos(t.saturating_sub(daemon.clock().now_ns())),
            (false, None) => Duration::MAX,
        };
        let result = waitset
            // Which attachment woke us does not matter: both are drained below.
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(ipc("waiting on the WaitSet"))?;
        if result == WaitSetRunResult::TerminationRequest {
            break;
        }
        more = drain(&mut daemon, &observations, &control, &mut publish, report);
        end_if_idle(&mut daemon, cfg, &mut seen, &mut last_obs, report);
        if let (Some(t), Some(p)) = (next_stats, stats_every) {
            let now = daemon.clock().now_ns();
            if now >= t {
                report(&stats_line(&mut daemon));
                next_stats = Some(now.saturating_add(p));
            }
        }
    }
    report(&format!("stopping: {}", stats_line(&mut daemon)));
    let resume = daemon.finish_resume();
    if let Some(server) = openpi {
        server.stop();
    }
    let logging = daemon.logger().is_some();
    daemon.shutdown()?;
    if let Some(line) = resume {
        report(&line);
    }
    report(if logging {
        "episode log finished; bye"
    } else {
        "bye"
    });
    Ok(())
}
