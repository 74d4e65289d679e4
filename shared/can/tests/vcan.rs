//! SocketCAN on the Linux kernel's own CAN stack (vcan). The build machines' kernel has no CAN, so
//! these run inside the QEMU VM that `tests/vm/run.sh` boots (`--ignored`); each test creates its
//! own vcan interface with `ip`, so they are independent of each other.

use std::process::Command;

use osl_can::frame::class;
use osl_can::{BusError, BusHealth, BusState, CanBus, CanFrame, ErrorFrame, Event, SocketCanBus};
use osl_rt::now_ns;

/// A vcan interface that exists for the life of the value.
struct Vcan(String);

fn ip(args: &[&str]) {
    let st = Command::new("ip").args(args).status().expect("run ip");
    assert!(st.success(), "ip {args:?} failed");
}

impl Vcan {
    fn new(name: &str) -> Vcan {
        ip(&["link", "add", "dev", name, "type", "vcan"]);
        ip(&["link", "set", name, "up"]);
        Vcan(name.to_string())
    }
}

impl Drop for Vcan {
    fn drop(&mut self) {
        let _ = Command::new("ip").args(["link", "del", &self.0]).status();
    }
}

/// Next event within 1 s (generous: the check is that it arrives, not how fast).
fn next(bus: &mut SocketCanBus) -> Option<Event> {
    bus.recv_until(now_ns() + 1_000_000_000).expect("read")
}

#[test]
#[ignore = "needs vcan: runs inside the VM (tests/vm/run.sh)"]
fn data_frames_both_formats() {
    let v = Vcan::new("vcant0");
    let mut a = SocketCanBus::open(&v.0).expect("open a");
    let mut b = SocketCanBus::open(&v.0).expect("open b");
    let ext = CanFrame::new_ext(0x168, &[0, 0, 5, 0xDC]).expect("fits");
    let std = CanFrame::new_std(0x7FF, &[1, 2, 3, 4, 5, 6, 7, 8]).expect("fits");
    let empty = CanFrame::new_ext(0x1FFF_FFFF, &[]).expect("fits");
    for f in [ext, std, empty] {
        a.send(&f).expect("send");
        assert_eq!(next(&mut b), Some(Event::Frame(f)));
    }
    // Nothing else queued: a deadline read returns empty-handed, and a past deadline polls once.
    assert_eq!(b.recv_until(now_ns() + 20_000_000), Ok(None));
    assert_eq!(b.try_recv(), Ok(None));
    // The sender does not receive its own frames (no CAN_RAW_RECV_OWN_MSGS).
    assert_eq!(a.try_recv(), Ok(None));
}

#[test]
#[ignore = "needs vcan: runs inside the VM (tests/vm/run.sh)"]
fn error_frames_drive_bus_health() {
    let v = Vcan::new("vcant1");
    let inj = SocketCanBus::open(&v.0).expect("open injector");
    let mut node = SocketCanBus::open(&v.0).expect("open node");
    let mut h = BusHealth::default();
    let frames = [
        (
            class::CRTL | class::CNT,
            [0, 0x0C, 0, 0, 0, 0, 100, 0],
            BusState::ErrorWarning,
        ),
        (
            class::CRTL,
            [0, 0x20, 0, 0, 0, 0, 0, 0],
            BusState::ErrorPassive,
        ),
        (class::BUSOFF, [0; 8], BusState::BusOff),
        (class::RESTARTED, [0; 8], BusState::ErrorActive),
    ];
    for (cls, data, want) in frames {
        inj.inject_error(&ErrorFrame::from_raw(cls, &data))
            .expect("inject");
        match next(&mut node) {
            Some(Event::Error(e)) => {
                assert_eq!(e.class, cls);
                h.on_error_frame(&e);
            }
            other => panic!("expected an error frame, got {other:?}"),
        }
        assert_eq!(h.state(), want);
    }
    assert_eq!((h.bus_off_events, h.restarts, h.counters), (1, 1, (100, 0)));
}

#[test]
#[ignore = "needs vcan: runs inside the VM (tests/vm/run.sh)"]
fn interface_down_and_gone() {
    let v = Vcan::new("vcant2");
    let mut a = SocketCanBus::open(&v.0).expect("open");
    let mut h = BusHealth::default();
    let f = CanFrame::new_ext(0x68, &[1]).expect("fits");
    ip(&["link", "set", &v.0, "down"]);
    let r = a.send(&f);
    assert_eq!(r, Err(BusError::Down));
    h.on_send(&r);
    assert_eq!(h.state(), BusState::Down);
    ip(&["link", "set", &v.0, "up"]);
    let r = a.send(&f);
    assert_eq!(r, Ok(()));
    h.on_send(&r);
    assert_eq!(h.state(), BusState::ErrorActive);
    assert_eq!(h.restarts, 1);
    // Deleted interface: the socket is dead for good; reopening by name fails until it is back.
    drop(v);
    let r = a.send(&f);
    assert!(
        matches!(r, Err(BusError::NoDevice | BusError::Down)),
        "send on a deleted interface: {r:?}"
    );
    h.on_send(&r);
    assert_eq!(h.state(), BusState::Down);
    assert!(SocketCanBus::open("vcant2").is_err());
    let v = Vcan::new("vcant2");
    let mut again = SocketCanBus::open(&v.0).expect("reopen");
    assert_eq!(again.send(&f), Ok(()));
}

#[test]
#[ignore = "needs vcan: runs inside the VM (tests/vm/run.sh)"]
fn open_refuses_missing_interface() {
    let e = SocketCanBus::open("nosuchcan0").err().expect("must fail");
    let msg = e.to_string();
    assert!(msg.contains("nosuchcan0") && msg.contains("open"), "{msg}");
}
