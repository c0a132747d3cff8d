//! iceoryx2 services: an observation and an action cross shared memory intact, a
//! reader sleeps on the event (WaitSet or timed wait) until the writer notifies it.
#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder, ipc};
use robot_io::Error;
use robot_io::payload::{
    ActionHeader, FLAG_IS_FIRST, ObservationHeader, ObservationSpec, Reason, STATUS_OK,
};
use robot_io::service::{
    ActionReceiver, ActionSender, ObservationReceiver, ObservationSender, ServiceNames,
    create_node, validate_observation,
};

fn names(test: &str) -> ServiceNames {
    ServiceNames::new(&format!("robot-io-test-{}-{test}", std::process::id()))
}

#[test]
fn observation_round_trip_over_shared_memory() {
    let names = names("obs");
    assert!(
        names.observation.starts_with("robottt/") && names.observation.ends_with("/observation")
    );
    let node = create_node().unwrap();
    let spec = ObservationSpec {
        state_dim: 14,
        n_cams: 3,
        height: 8,
        width: 8,
    };
    let rx = ObservationReceiver::open(&node, &names.observation).unwrap();
    let tx = ObservationSender::open(&node, &names.observation, spec.payload_len()).unwrap();
    let state: Vec<f32> = (0..14).map(|i| (i as f32).sin()).collect();
    let mut hdr = ObservationHeader::new(41, 123_456_789, &state, &spec).unwrap();
    hdr.episode_id = 9;
    hdr.flags = FLAG_IS_FIRST;
    let img: Vec<u8> = (0..spec.payload_len())
        .map(|i| (i * 7 % 251) as u8)
        .collect();
    assert_eq!(tx.send(&hdr, &img).unwrap(), 1);
    let s = rx.wait(Duration::from_secs(2)).unwrap().expect("a sample");
    assert_eq!(*s.user_header(), hdr);
    assert_eq!(s.payload(), &img[..]);
    assert_eq!(validate_observation(&s, &spec), Ok(()));
    drop(s);

    // A malformed observation arrives, and validation names the problem.
    tx.send(&hdr, &img[..img.len() - 3]).unwrap();
    let s = rx.wait(Duration::from_secs(2)).unwrap().unwrap();
    assert_eq!(
        validate_observation(&s, &spec),
        Err(Reason::PayloadLengthMismatch)
    );
    drop(s);

    // Over the publisher's size: refused before loaning.
    let big = vec![0u8; spec.payload_len() + 1];
    assert!(matches!(tx.send(&hdr, &big), Err(Error::Limit { .. })));

    // Nothing sent: the wait sleeps for the timeout and returns None.
    let t0 = Instant::now();
    assert!(rx.wait(Duration::from_millis(60)).unwrap().is_none());
    assert!(
        t0.elapsed() >= Duration::from_millis(50),
        "{:?}",
        t0.elapsed()
    );
}

#[test]
fn waitset_wakes_on_an_action_from_another_thread() {
    let names = names("act");
    let node = create_node().unwrap();
    let rx = ActionReceiver::open(&node, &names.action).unwrap();
    let chunk: Vec<f32> = (0..16 * 14).map(|i| i as f32 * 0.01).collect();
    let sent = chunk.clone();
    let name = names.action.clone();
    let writer = std::thread::spawn(move || {
        let node = create_node().unwrap();
        let tx = ActionSender::open(&node, &name, 16 * 14).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        let h = ActionHeader {
            seq: 1,
            observation_seq: 41,
            latency_ns: 4_200_000,
            status: STATUS_OK,
            reason: 0,
            horizon: 16,
            action_dim: 14,
        };
        tx.send(&h, &sent).unwrap();
        // Keep the publisher alive until the reader has the sample.
        std::thread::sleep(Duration::from_millis(300));
    });
    let waitset = WaitSetBuilder::new().create::<ipc::Service>().unwrap();
    let guard = waitset.attach_notification(rx.listener()).unwrap();
    let mut got = None;
    let t0 = Instant::now();
    waitset
        .wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(&guard) {
                    rx.listener().try_wait(|_| {}).unwrap();
                    got = rx
                        .try_receive()
                        .unwrap()
                        .map(|s| (*s.user_header(), s.payload().to_vec()));
                }
                CallbackProgression::Stop
            },
            Duration::from_secs(5),
        )
        .unwrap();
    let (h, data) = got.expect("woken by the notification with a sample waiting");
    assert!(
        t0.elapsed() >= Duration::from_millis(50),
        "woke before the send"
    );
    assert_eq!((h.observation_seq, h.horizon, h.action_dim), (41, 16, 14));
    assert_eq!(h.validate(data.len()), Ok(()));
    assert_eq!(data, chunk);
    writer.join().unwrap();
}

#[test]
fn control_request_gets_a_response() {
    use robot_io::payload::{Command, ControlRequest, ControlResponse};
    use robot_io::service::{ControlClient, ControlServer};
    let names = names("ctl");
    let node = create_node().unwrap();
    let server = ControlServer::open(&node, &names.control).unwrap();
    let name = names.control.clone();
    let client = std::thread::spawn(move || {
        let node = create_node().unwrap();
        let c = ControlClient::open(&node, &name).unwrap();
        let req = ControlRequest::new(Command::LoadContext, "/tmp/ep.mcap").unwrap();
        c.request(&req, Duration::from_secs(5)).unwrap()
    });
    // The daemon's loop: sleep on the control event, answer what is waiting.
    let mut answered = 0;
    for _ in 0..50 {
        server
            .listener()
            .timed_wait(|_| {}, Duration::from_millis(100))
            .unwrap();
        answered += server
            .serve_pending(|req| {
                let mut r = ControlResponse {
                    command: req.command,
                    context_len: 17,
                    ..ControlResponse::default()
                };
                r.set_message(req.path().unwrap_or("bad path"));
                r
            })
            .unwrap();
        if answered > 0 {
            break;
        }
    }
    assert_eq!(answered, 1);
    let resp = client.join().unwrap().expect("a response");
    assert_eq!(
        (resp.command, resp.status, resp.context_len),
        (Command::LoadContext as u32, 0, 17)
    );
    assert_eq!(resp.message(), Some("/tmp/ep.mcap"));
}
