//! The MIP driver end to end through a real pseudo-terminal: the driver opens the slave side with
//! its own termios path, and a small simulated 3DM-GX5 on the master side answers the setup
//! commands and streams sensor packets.
//!
//! What this cannot show: the real device's firmware (its exact ACK timing, which commands a
//! given model NACKs), USB-serial bridge latency and real baud-rate framing errors (a pty ignores
//! the baud rate); those are bench tests on the leg.

use std::ffi::CStr;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use osl_sensors::mip::{
    self, AckCode, G, MipError, MipImu, MipImuCfg, Mounting, Parser, RateError, desc,
};
use osl_sensors::{SensorDevice, SensorError};

/// A pty pair: we keep the master, the driver opens the slave by path.
struct Pty {
    master: OwnedFd,
    slave: PathBuf,
}

fn open_pty() -> Pty {
    // SAFETY: plain libc calls on a descriptor we own; ptsname_r writes a NUL-terminated path
    // into our buffer.
    unsafe {
        let fd = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC);
        assert!(fd >= 0, "posix_openpt: {}", std::io::Error::last_os_error());
        let master = OwnedFd::from_raw_fd(fd);
        assert_eq!(libc::grantpt(fd), 0, "grantpt");
        assert_eq!(libc::unlockpt(fd), 0, "unlockpt");
        let mut name = [0 as libc::c_char; 128];
        assert_eq!(libc::ptsname_r(fd, name.as_mut_ptr(), name.len()), 0);
        let slave = PathBuf::from(
            CStr::from_ptr(name.as_ptr())
                .to_str()
                .expect("pty name is ASCII"),
        );
        // The simulator polls; it must never block forever on a read or a write.
        let fl = libc::fcntl(fd, libc::F_GETFL);
        assert_eq!(libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK), 0);
        Pty { master, slave }
    }
}

/// What the simulated device does and has seen.
#[derive(Default)]
struct SimState {
    /// Base rate it reports.
    base_rate: u16,
    /// NACK the message format with this code.
    nack_format: Option<u8>,
    /// (descriptor set, command) of every command received, in order.
    commands: Mutex<Vec<(u8, u8)>>,
    /// Data bytes of the last message-format command.
    format: Mutex<Vec<u8>>,
    /// Data bytes of the last datastream-control command.
    stream_ctl: Mutex<Vec<u8>>,
    /// Sample streamed (g, rad/s).
    sample: Mutex<([f32; 3], [f32; 3])>,
    /// Attitude streamed on the filter stream (NED → chip) and its valid flag.
    attitude: Mutex<([[f32; 3]; 3], bool)>,
    /// A filter-less model (GX5-10): the filter commands are unknown.
    no_filter: bool,
    /// Data bytes of the last filter message-format command.
    filter_format: Mutex<Vec<u8>>,
    filter_enabled: AtomicBool,
    filter_sent: AtomicU64,
    stream_enabled: AtomicBool,
    streaming: AtomicBool,
    /// Send the next packet with one payload byte flipped.
    corrupt_next: AtomicBool,
    corrupted_sent: AtomicU64,
    packets_sent: AtomicU64,
    stop: AtomicBool,
}

fn sim_write(fd: i32, mut data: &[u8], st: &SimState) {
    // Whole packets only: a partial write would be garbage the test does not account for.
    while !data.is_empty() && !st.stop.load(Ordering::Relaxed) {
        // SAFETY: `data` is valid for its length.
        let n = unsafe { libc::write(fd, data.as_ptr().cast(), data.len()) };
        if n > 0 {
            data = &data[n as usize..];
        } else {
            let mut p = libc::pollfd {
                fd,
                events: libc::POLLOUT,
                revents: 0,
            };
            // SAFETY: one valid pollfd.
            unsafe { libc::poll(&mut p, 1, 10) };
        }
    }
}

fn reply(st: &SimState, set: u8, cmd: u8, data: &[u8]) -> mip::Encoded {
    st.commands.lock().expect("lock").push((set, cmd));
    let ack = |code: u8| [cmd, code];
    match (set, cmd) {
        (desc::CMD_3DM_SET, desc::GET_IMU_BASE_RATE) => mip::encode(
            set,
            &[
                (desc::REPLY_ACK, &ack(0)),
                (desc::REPLY_IMU_BASE_RATE, &st.base_rate.to_be_bytes()),
            ],
        ),
        (desc::CMD_3DM_SET, desc::IMU_MESSAGE_FORMAT) => {
            *st.format.lock().expect("lock") = data.to_vec();
            mip::encode(set, &[(desc::REPLY_ACK, &ack(st.nack_format.unwrap_or(0)))])
        }
        (desc::CMD_3DM_SET, desc::GET_FILTER_BASE_RATE | desc::FILTER_MESSAGE_FORMAT)
            if st.no_filter =>
        {
            mip::encode(set, &[(desc::REPLY_ACK, &ack(1))])
        }
        (desc::CMD_3DM_SET, desc::GET_FILTER_BASE_RATE) => mip::encode(
            set,
            &[
                (desc::REPLY_ACK, &ack(0)),
                (desc::REPLY_FILTER_BASE_RATE, &st.base_rate.to_be_bytes()),
            ],
        ),
        (desc::CMD_3DM_SET, desc::FILTER_MESSAGE_FORMAT) => {
            *st.filter_format.lock().expect("lock") = data.to_vec();
            mip::encode(set, &[(desc::REPLY_ACK, &ack(0))])
        }
        (desc::CMD_3DM_SET, desc::DATASTREAM_CONTROL) => {
            match data {
                [0x01, desc::LEGACY_FILTER_STREAM, on] => {
                    st.filter_enabled.store(*on == 1, Ordering::SeqCst);
                }
                _ => {
                    *st.stream_ctl.lock().expect("lock") = data.to_vec();
                    st.stream_enabled
                        .store(data == [0x01, desc::LEGACY_IMU_STREAM, 1], Ordering::SeqCst);
                }
            }
            mip::encode(set, &[(desc::REPLY_ACK, &ack(0))])
        }
        (desc::BASE_SET, desc::SET_IDLE) => {
            st.streaming.store(false, Ordering::SeqCst);
            mip::encode(set, &[(desc::REPLY_ACK, &ack(0))])
        }
        (desc::BASE_SET, desc::RESUME) => {
            st.streaming
                .store(st.stream_enabled.load(Ordering::SeqCst), Ordering::SeqCst);
            mip::encode(set, &[(desc::REPLY_ACK, &ack(0))])
        }
        (desc::BASE_SET, desc::PING) => mip::encode(set, &[(desc::REPLY_ACK, &ack(0))]),
        _ => mip::encode(set, &[(desc::REPLY_ACK, &ack(1))]),
    }
    .expect("reply fits")
}

/// Runs the simulated device on `master` until `stop`.
fn spawn_sim(master: OwnedFd, st: Arc<SimState>) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let fd = master.as_raw_fd();
        let mut parser = Parser::new();
        let mut buf = [0u8; 256];
        let mut last_sent = Instant::now();
        while !st.stop.load(Ordering::Relaxed) {
            let mut p = libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd.
            unsafe { libc::poll(&mut p, 1, 1) };
            // SAFETY: `buf` is valid for its length.
            let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
            if n > 0 {
                let mut replies = Vec::new();
                parser.feed(&buf[..n as usize], |pk| {
                    let f = pk.fields().next().expect("a command has a field");
                    replies.push(reply(&st, pk.descriptor_set(), f.descriptor, f.data));
                });
                for r in replies {
                    sim_write(fd, r.bytes(), &st);
                }
            }
            // 200 Hz, as the OSL SDK streams.
            if st.streaming.load(Ordering::SeqCst)
                && last_sent.elapsed() >= Duration::from_millis(5)
            {
                last_sent = Instant::now();
                let (a, g) = *st.sample.lock().expect("lock");
                let mut pkt = mip::sensor_packet(a, g).bytes().to_vec();
                let corrupt = st.corrupt_next.swap(false, Ordering::SeqCst);
                if corrupt {
                    // First byte of accelerometer x (0.0 → 0x7F…: 1.7e38 g if it were believed).
                    pkt[6] ^= 0x7F;
                }
                sim_write(fd, &pkt, &st);
                st.packets_sent.fetch_add(1, Ordering::SeqCst);
                if corrupt {
                    st.corrupted_sent.fetch_add(1, Ordering::SeqCst);
                }
                if st.filter_enabled.load(Ordering::SeqCst) {
                    let (m, ok) = *st.attitude.lock().expect("lock");
                    sim_write(fd, mip::filter_packet(m, ok).bytes(), &st);
                    st.filter_sent.fetch_add(1, Ordering::SeqCst);
                }
            }
        }
    })
}

fn cfg(rate_hz: u16) -> MipImuCfg {
    MipImuCfg {
        rate_hz,
        // Generous: the machine running the tests may be loaded; staleness is checked by
        // counting cycles, not by time.
        stale_cycles: 50,
        command_timeout_ms: 2000,
        ..MipImuCfg::new("shank_imu")
    }
}

/// Reads once per 10 ms "cycle" until `done` accepts a result; panics after `max` cycles.
fn read_until(
    imu: &mut MipImu,
    max: u32,
    mut done: impl FnMut(&Result<mip::Reading, SensorError>) -> bool,
) -> (
    Result<mip::Reading, SensorError>,
    Vec<Result<mip::Reading, SensorError>>,
) {
    let mut seen = Vec::new();
    for _ in 0..max {
        let r = imu.read(0);
        if done(&r) {
            return (r, seen);
        }
        seen.push(r);
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!(
        "condition not met in {max} cycles; last results: {:?}",
        seen.last()
    );
}

#[test]
fn setup_stream_mounting_corruption_and_staleness() {
    let pty = open_pty();
    let st = Arc::new(SimState {
        base_rate: 500,
        sample: Mutex::new(([0.5, -1.0, 0.25], [1.0, 2.0, -0.5])),
        ..SimState::default()
    });
    let sim = spawn_sim(pty.master, st.clone());
    // Chip x along the segment's y, chip y along the segment's -x.
    let mounting =
        Mounting::new([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).expect("a rotation");
    let mut imu = MipImu::open(
        &pty.slave,
        MipImuCfg {
            mounting,
            ..cfg(250)
        },
    )
    .expect("setup");

    assert_eq!(imu.base_rate_hz(), 500);
    assert_eq!(
        *st.commands.lock().expect("lock"),
        vec![
            (desc::BASE_SET, desc::PING),
            (desc::BASE_SET, desc::SET_IDLE),
            (desc::CMD_3DM_SET, desc::GET_IMU_BASE_RATE),
            (desc::CMD_3DM_SET, desc::IMU_MESSAGE_FORMAT),
            (desc::CMD_3DM_SET, desc::DATASTREAM_CONTROL),
            (desc::BASE_SET, desc::RESUME),
        ]
    );
    // Apply, 2 quantities, accel and gyro each at decimation 2 (500 Hz / 2 = 250 Hz).
    assert_eq!(
        *st.format.lock().expect("lock"),
        vec![
            0x01,
            0x02,
            desc::SCALED_ACCEL,
            0x00,
            0x02,
            desc::SCALED_GYRO,
            0x00,
            0x02
        ]
    );
    assert_eq!(*st.stream_ctl.lock().expect("lock"), vec![0x01, 0x01, 0x01]);

    // Chip accel (0.5, -1, 0.25) g → segment (1, 0.5, 0.25) g; gyro (1, 2, -0.5) → (-2, 1, -0.5).
    let (r, _) = read_until(&mut imu, 500, |r| r.is_ok());
    let r = r.expect("a reading");
    let want_acc = [G, 0.5 * G, 0.25 * G];
    for (got, want) in r.acc_m_s2.iter().zip(want_acc) {
        assert!((got - want).abs() < 1e-5, "{:?}", r.acc_m_s2);
    }
    assert_eq!(r.gyro_rad_s, [-2.0, 1.0, -0.5]);
    assert_eq!(r.block()[3..], [-2.0, 1.0, -0.5]);

    // New values; the first packet carrying them is corrupted on the wire.
    let stats0 = imu.stats();
    assert_eq!(stats0.parser.bad_checksums, 0);
    // Rescanning the corrupted packet must not meet a false sync in its checksum bytes,
    // or the count below would be 2: check the premise rather than assume it.
    let new = ([0.0, 0.0, -1.0], [0.25, 0.0, 0.0]);
    let pkt = mip::sensor_packet(new.0, new.1);
    assert_ne!(
        pkt.bytes()[pkt.bytes().len() - 2..],
        [mip::SYNC1, mip::SYNC2]
    );
    {
        let mut s = st.sample.lock().expect("lock");
        *s = new;
        st.corrupt_next.store(true, Ordering::SeqCst);
    }
    let (r, seen) = read_until(
        &mut imu,
        500,
        |r| matches!(r, Ok(x) if x.gyro_rad_s == [0.0, 0.25, 0.0] && x.age_cycles == 0),
    );
    let r = r.expect("new values");
    assert!((r.acc_m_s2[2] + G).abs() < 1e-5);
    assert_eq!(st.corrupted_sent.load(Ordering::SeqCst), 1);
    assert!(
        seen.iter().all(|r| r.is_ok()),
        "the corrupted packet was not decoded: {seen:?}"
    );
    let stats = imu.stats();
    assert_eq!(stats.parser.bad_checksums, 1, "{stats:?}");
    assert_eq!(stats.invalid, 0);
    assert!(stats.samples >= 2);

    // The device goes quiet: held samples age, then the stale error with the configured count.
    st.streaming.store(false, Ordering::SeqCst);
    let (r, seen) = read_until(&mut imu, 500, |r| r.is_err());
    assert_eq!(r, Err(SensorError::NotResponding(50)));
    let held: Vec<u32> = seen
        .iter()
        .filter_map(|r| r.as_ref().ok())
        .map(|x| x.age_cycles)
        .collect();
    assert!(held.ends_with(&[47, 48, 49]), "{held:?}");

    // Shutdown idles the device.
    imu.stop().expect("idle");
    assert_eq!(
        st.commands.lock().expect("lock").last(),
        Some(&(desc::BASE_SET, desc::SET_IDLE))
    );
    st.stop.store(true, Ordering::SeqCst);
    sim.join().expect("simulator thread");
}

#[test]
fn silent_device_times_out() {
    let pty = open_pty();
    // The master stays open (the line is up) but nothing ever answers.
    let e = MipImu::open(
        &pty.slave,
        MipImuCfg {
            command_timeout_ms: 100,
            ..cfg(250)
        },
    )
    .err()
    .expect("no answer");
    assert!(
        matches!(
            e,
            MipError::Timeout {
                command: "ping",
                ms: 100
            }
        ),
        "{e}"
    );
    assert_eq!(e.to_string(), "MIP IMU: no answer to ping within 100 ms");
    drop(pty.master);
}

#[test]
fn nack_is_reported_with_its_code() {
    let pty = open_pty();
    let st = Arc::new(SimState {
        base_rate: 500,
        nack_format: Some(0x03),
        ..SimState::default()
    });
    let sim = spawn_sim(pty.master, st.clone());
    let e = MipImu::open(&pty.slave, cfg(250)).err().expect("refused");
    assert!(
        matches!(
            e,
            MipError::Nack {
                command: "IMU message format",
                code: AckCode::InvalidParameter
            }
        ),
        "{e}"
    );
    assert_eq!(
        e.to_string(),
        "MIP IMU: IMU message format refused: invalid parameter (0x03)"
    );
    st.stop.store(true, Ordering::SeqCst);
    sim.join().expect("simulator thread");
}

#[test]
fn rate_not_dividing_the_base_is_refused_before_configuring() {
    let pty = open_pty();
    let st = Arc::new(SimState {
        base_rate: 500,
        ..SimState::default()
    });
    let sim = spawn_sim(pty.master, st.clone());
    // The SDK's default 200 Hz: 500 / 200 is not whole.
    let e = MipImu::open(&pty.slave, cfg(200)).err().expect("refused");
    assert!(
        matches!(
            e,
            MipError::Rate(RateError {
                rate_hz: 200,
                base_hz: 500,
                below: 125,
                above: 250
            })
        ),
        "{e}"
    );
    assert!(
        !st.commands
            .lock()
            .expect("lock")
            .contains(&(desc::CMD_3DM_SET, desc::IMU_MESSAGE_FORMAT)),
        "no format was sent"
    );
    st.stop.store(true, Ordering::SeqCst);
    sim.join().expect("simulator thread");
}

#[test]
fn orientation_streams_the_filter_attitude_as_up() {
    let pty = open_pty();
    // The thigh pitched 20° forward: up in chip axes (sin, 0, cos); the attitude's third column
    // (gravity's direction) is its opposite.
    let th = 20f32.to_radians();
    let (sn, cs) = th.sin_cos();
    let st = Arc::new(SimState {
        base_rate: 500,
        sample: Mutex::new(([sn, 0.0, cs], [0.0; 3])),
        attitude: Mutex::new(([[cs, 0.0, -sn], [0.0, -1.0, 0.0], [-sn, 0.0, -cs]], true)),
        ..SimState::default()
    });
    let sim = spawn_sim(pty.master, st.clone());
    let mut imu = MipImu::open(
        &pty.slave,
        MipImuCfg {
            orientation: true,
            ..cfg(250)
        },
    )
    .expect("open with orientation");
    // Filter message format: apply, one entry, attitude matrix at 500 / 250 = 2.
    assert_eq!(
        *st.filter_format.lock().expect("lock"),
        [0x01, 0x01, desc::ATT_MATRIX, 0x00, 0x02]
    );
    let cmds = st.commands.lock().expect("lock").clone();
    let at = |c: u8| cmds.iter().position(|x| *x == (desc::CMD_3DM_SET, c));
    assert!(
        at(desc::GET_FILTER_BASE_RATE) < at(desc::FILTER_MESSAGE_FORMAT)
            && cmds.last() == Some(&(desc::BASE_SET, desc::RESUME)),
        "{cmds:?}"
    );
    let (r, _) = read_until(&mut imu, 300, |r| r.as_ref().is_ok_and(|r| r.up.is_some()));
    let up = r.expect("valid").up.expect("up");
    let tilt = up[0].atan2(up[2]);
    assert!((tilt - th).abs() < 1e-5, "tilt {tilt} vs {th}");
    // The filter not converged: the sensor data stays valid, up goes away and is counted.
    st.attitude.lock().expect("lock").1 = false;
    let (r, _) = read_until(&mut imu, 300, |r| r.as_ref().is_ok_and(|r| r.up.is_none()));
    assert!(r.is_ok());
    let s = imu.stats();
    assert!(s.orientations > 0 && s.orientation_invalid > 0, "{s:?}");
    st.stop.store(true, Ordering::SeqCst);
    sim.join().expect("sim");
}

#[test]
fn orientation_on_a_model_without_the_filter_is_refused() {
    let pty = open_pty();
    let st = Arc::new(SimState {
        base_rate: 500,
        no_filter: true,
        ..SimState::default()
    });
    let sim = spawn_sim(pty.master, st.clone());
    let e = MipImu::open(
        &pty.slave,
        MipImuCfg {
            orientation: true,
            ..cfg(250)
        },
    )
    .err()
    .expect("a GX5-10 has no filter");
    assert!(
        matches!(
            e,
            MipError::Nack {
                command: "get filter base rate",
                code: AckCode::UnknownCommand
            }
        ),
        "{e}"
    );
    st.stop.store(true, Ordering::SeqCst);
    sim.join().expect("sim");
}
