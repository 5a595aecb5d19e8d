//! A fusion service outside imubus, in Rust, written from docs/contract.md alone with the `zenoh`
//! crate: CALIBRATED payloads in on imu/<device>/calibrated, ATTITUDE payloads out on
//! imu/<device>/attitude/<name>, a liveliness token on imu/<device>/alive/<name> and a JSON status
//! report on imu/<device>/status/<name> once a second. The filter is a complementary filter on the
//! up vector: the gyro turns it, the accelerometer pulls it back with time constant --tau.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use zenoh::bytes::Encoding;
use zenoh::Wait;

// The wire contract (docs/contract.md, "Binary payloads").
const MAGIC: &[u8; 4] = b"IMUB";
const VERSION: u8 = 1;
const HEADER: usize = 12;
const KIND_CALIBRATED: u8 = 2;
const KIND_ATTITUDE: u8 = 3;
const CALIBRATED_SIZE: usize = 80;
const ATTITUDE_SIZE: usize = 164;
const MAX_PAYLOAD_BYTES: usize = 4 * 1024 * 1024;

// Flags (docs/contract.md, "Flags").
const GYRO_Z_ABSENT: u32 = 1 << 0;
const ZERO_RATE_UNCALIBRATED: u32 = 1 << 1;
const ACC_SATURATED: u32 = 1 << 2;
const GYRO_SATURATED: u32 = 1 << 3;
const GAP: u32 = 1 << 4;
const ACC_IGNORED: u32 = 1 << 5;
const GYRO_SKIPPED: u32 = 1 << 6;
const INPUT_REJECTED: u32 = 1 << 8;
const RESTART: u32 = 1 << 9;
// Input flags that still describe the attitude computed from the sample, so they are passed on.
const PASSED_ON: u32 = GAP | RESTART | ZERO_RATE_UNCALIBRATED | ACC_SATURATED | GYRO_SATURATED | GYRO_Z_ABSENT;

const DEFAULT_RENDEZVOUS: &str = "tcp/127.0.0.1:7447";
const USAGE: &str = "usage: imubus-external-fuse [--device NAME] [--name NAME] [--tau SECONDS] [--duration SECONDS] \
[--zenoh-mode peer|client] [--zenoh-connect ENDPOINTS] [--zenoh-listen ENDPOINTS] [--zenoh-config FILE]";

/// The command line; each --zenoh-* option is also read from IMUBUS_ZENOH_<NAME>, as imubus does.
struct Options {
    device: String,
    name: String,
    tau_s: f64,
    duration_s: Option<f64>,
    mode: Option<String>,
    connect: Option<String>,
    listen: Option<String>,
    config: Option<String>,
}

fn key_chunk(text: &str, what: &str) -> Result<String, String> {
    let ok = !text.is_empty() && text.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c));
    if ok { Ok(text.to_string()) } else { Err(format!("invalid {what} {text:?}: use letters, digits, '_', '-' or '.'")) }
}

fn positive(text: &str, what: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{what} must be a positive number of seconds, got {text:?}")),
    }
}

fn parse_args() -> Result<Options, String> {
    let env = |name: &str| std::env::var(format!("IMUBUS_ZENOH_{name}")).ok();
    let mut o = Options {
        device: std::env::var("IMUBUS_DEVICE").unwrap_or_else(|_| "imu0".into()),
        name: "external_rust".into(), tau_s: 0.5, duration_s: None,
        mode: env("MODE"), connect: env("CONNECT"), listen: env("LISTEN"), config: env("CONFIG"),
    };
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        if flag == "-h" || flag == "--help" {
            println!("{USAGE}");
            std::process::exit(0);
        }
        let value = args.next().ok_or(format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--device" => o.device = key_chunk(&value, "device")?,
            "--name" => o.name = key_chunk(&value, "name")?,
            "--tau" => o.tau_s = positive(&value, "--tau")?,
            "--duration" => o.duration_s = Some(positive(&value, "--duration")?),
            "--zenoh-mode" => o.mode = Some(value),
            "--zenoh-connect" => o.connect = Some(value),
            "--zenoh-listen" => o.listen = Some(value),
            "--zenoh-config" => o.config = Some(value),
            _ => return Err(format!("unknown option {flag}")),
        }
    }
    Ok(o)
}

/// 'a,b' -> ["a", "b"] as a JSON5 list; 'none' -> [].
fn endpoints(text: &str) -> String {
    let items: Vec<String> = text.split(',').map(str::trim).filter(|e| !e.is_empty() && *e != "none")
        .map(|e| format!("{e:?}")).collect();
    format!("[{}]", items.join(","))
}

/// The Zenoh config imubus's own session set-up builds from the same options (docs/contract.md, Sessions).
fn zenoh_config(o: &Options) -> Result<zenoh::Config, String> {
    let err = |e: zenoh::Error| e.to_string();
    let mut c = match &o.config {
        Some(path) => zenoh::Config::from_file(path).map_err(err)?,
        None => zenoh::Config::default(),
    };
    let mode = o.mode.clone().or(if o.config.is_none() { Some("peer".into()) } else { None });
    if let Some(m) = &mode {
        c.insert_json5("mode", &format!("{m:?}")).map_err(err)?;
    }
    let (connect, listen) = if o.config.is_none() {
        let peer = mode.as_deref() == Some("peer");
        (o.connect.clone().or(Some(DEFAULT_RENDEZVOUS.into())),
         o.listen.clone().or(Some(if peer { "tcp/127.0.0.1:0" } else { "none" }.into())))
    } else {
        (o.connect.clone(), o.listen.clone())
    };
    if let Some(e) = connect {
        c.insert_json5("connect/endpoints", &endpoints(&e)).map_err(err)?;
    }
    if let Some(e) = listen {
        c.insert_json5("listen/endpoints", &endpoints(&e)).map_err(err)?;
    }
    if o.config.is_none() {
        c.insert_json5("scouting/multicast/enabled", "false").map_err(err)?;
    }
    Ok(c)
}

/// One CALIBRATED record: the sample header, acc (m/s²) and gyro (rad/s) in the sensor frame.
struct Calibrated {
    seq: u64,
    t_sensor_ns: i64,
    t_host_ns: i64,
    flags: u32,
    acc: [f64; 3],
    gyro: [f64; 3],
}

fn u32_at(b: &[u8], at: usize) -> u32 { u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) }
fn u64_at(b: &[u8], at: usize) -> u64 { u64::from_le_bytes(b[at..at + 8].try_into().unwrap()) }
fn f64_at(b: &[u8], at: usize) -> f64 { f64::from_le_bytes(b[at..at + 8].try_into().unwrap()) }
fn vec3_at(b: &[u8], at: usize) -> [f64; 3] { [f64_at(b, at), f64_at(b, at + 8), f64_at(b, at + 16)] }

/// A CALIBRATED payload's records; a payload the contract does not allow is an error, never a crash.
fn decode(p: &[u8]) -> Result<Vec<Calibrated>, String> {
    if p.len() < HEADER || p.len() > MAX_PAYLOAD_BYTES {
        return Err(format!("payload of {} bytes", p.len()));
    }
    if &p[0..4] != MAGIC || p[4] != VERSION || p[5] != KIND_CALIBRATED {
        return Err(format!("not a version {VERSION} CALIBRATED payload (magic {:?}, version {}, kind {})",
                           &p[0..4], p[4], p[5]));
    }
    let size = u16::from_le_bytes([p[6], p[7]]) as usize;
    let count = u32_at(p, 8) as usize;
    if size != CALIBRATED_SIZE || p.len() != HEADER + count * size {
        return Err(format!("{} bytes do not hold {count} records of {size} bytes", p.len()));
    }
    Ok((0..count).map(|i| {
        let r = &p[HEADER + i * size..HEADER + (i + 1) * size];
        Calibrated { seq: u64_at(r, 0), t_sensor_ns: u64_at(r, 8) as i64, t_host_ns: u64_at(r, 16) as i64,
                     flags: u32_at(r, 24), acc: vec3_at(r, 28), gyro: vec3_at(r, 52) }
    }).collect())
}

fn norm(v: [f64; 3]) -> f64 { (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() }
fn scale(v: [f64; 3], k: f64) -> [f64; 3] { [v[0] * k, v[1] * k, v[2] * k] }
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// The complementary filter: `up` is the unit up direction in the sensor frame (the seed's Rest).
struct Filter {
    tau_s: f64,
    up: Option<[f64; 3]>,
    t_last_ns: i64,
}

impl Filter {
    /// One sample: the new up vector and the filter's own flags.
    fn step(&mut self, s: &Calibrated) -> ([f64; 3], u32) {
        let acc_norm = norm(s.acc);
        let acc_ok = acc_norm.is_finite() && acc_norm > 1e-6 && s.flags & ACC_SATURATED == 0;
        let gyro_ok = s.gyro.iter().all(|g| g.is_finite()) && s.flags & GYRO_SATURATED == 0;
        let dt = (s.t_sensor_ns - self.t_last_ns) as f64 * 1e-9;
        // Start afresh at a restart, or where time went back or jumped (a gap the gyro cannot bridge).
        if s.flags & RESTART != 0 || !(0.0..=1.0).contains(&dt) {
            self.up = None;
        }
        let Some(up) = self.up else {
            if !acc_ok {
                return ([0.0, 0.0, 1.0], INPUT_REJECTED | ACC_IGNORED | GYRO_SKIPPED);
            }
            self.up = Some(scale(s.acc, 1.0 / acc_norm));
            self.t_last_ns = s.t_sensor_ns;
            return (self.up.unwrap(), GYRO_SKIPPED);
        };
        let mut flags = 0;
        // The up direction is fixed in the earth frame, so in the sensor frame it turns as d(up)/dt = up × ω.
        let mut next = up;
        if gyro_ok {
            let turn = cross(up, s.gyro);
            next = [up[0] + turn[0] * dt, up[1] + turn[1] * dt, up[2] + turn[2] * dt];
        } else {
            flags |= GYRO_SKIPPED;
        }
        if acc_ok {
            let k = dt / (self.tau_s + dt);
            let a = scale(s.acc, 1.0 / acc_norm);
            next = [next[0] + k * (a[0] - next[0]), next[1] + k * (a[1] - next[1]), next[2] + k * (a[2] - next[2])];
        } else {
            flags |= ACC_IGNORED;
        }
        let n = norm(next);
        if n.is_finite() && n > 1e-9 {
            self.up = Some(scale(next, 1.0 / n));
        } else {
            flags |= INPUT_REJECTED; // the previous state is repeated
        }
        self.t_last_ns = s.t_sensor_ns;
        (self.up.unwrap(), flags)
    }
}

/// Roll and pitch (Z-Y-X) of an up vector, and the sensor-to-earth quaternion w, x, y, z with yaw zero.
fn attitude_of(up: [f64; 3]) -> (f64, f64, [f64; 4]) {
    let roll = up[1].atan2(up[2]);
    let pitch = (-up[0]).atan2(up[1].hypot(up[2]));
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    (roll, pitch, [cr * cp, sr * cp, cr * sp, -sr * sp])
}

/// An ATTITUDE payload: seq and times copied from the input, q, rest and the angles derived from rest.
fn encode(out: &[(&Calibrated, [f64; 3], u32)]) -> Vec<u8> {
    let mut b = Vec::with_capacity(HEADER + out.len() * ATTITUDE_SIZE);
    b.extend_from_slice(MAGIC);
    b.extend_from_slice(&[VERSION, KIND_ATTITUDE]);
    b.extend_from_slice(&(ATTITUDE_SIZE as u16).to_le_bytes());
    b.extend_from_slice(&(out.len() as u32).to_le_bytes());
    for (s, up, flags) in out {
        let (roll, pitch, q) = attitude_of(*up);
        b.extend_from_slice(&s.seq.to_le_bytes());
        b.extend_from_slice(&s.t_sensor_ns.to_le_bytes());
        b.extend_from_slice(&s.t_host_ns.to_le_bytes());
        b.extend_from_slice(&flags.to_le_bytes());
        let clip = |v: f64| v.clamp(-1.0, 1.0);
        let fields = [q[0], q[1], q[2], q[3], up[0], up[1], up[2], up[0].atan2(up[2]), up[1].atan2(up[2]),
                      clip(up[0]).acos(), clip(up[1]).acos(), clip(up[2]).acos(), roll, pitch, 0.0, 0.0, 0.0];
        for v in fields {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b
}

fn now_ns() -> i64 { SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0) }

/// The service's health, as every imubus service reports it (docs/contract.md, Status reports).
struct Health {
    started: Instant,
    counters: BTreeMap<&'static str, u64>,
    previous: (Instant, BTreeMap<&'static str, u64>),
    latency_ms: Vec<f64>,
}

impl Health {
    fn report(&mut self, o: &Options, state: &str) -> String {
        let now = Instant::now();
        let period = now.duration_since(self.previous.0).as_secs_f64().max(1e-9);
        let counters: Vec<String> = self.counters.iter().map(|(k, v)| format!("\"{k}\":{v}")).collect();
        let rates: Vec<String> = self.counters.iter()
            .map(|(k, v)| format!("\"{k}\":{:.2}", (v - self.previous.1.get(k).unwrap_or(&0)) as f64 / period))
            .collect();
        let mut text = format!(
            "{{\"service\":\"{}\",\"device\":\"{}\",\"pid\":{},\"state\":\"{state}\",\"uptime_s\":{:.3},\"time_ns\":{},\
             \"counters\":{{{}}},\"rates_hz\":{{{}}},\"detail\":{{\"language\":\"rust\",\"filter\":\"complementary\",\
             \"tau_s\":{}}}",
            o.name, o.device, std::process::id(), now.duration_since(self.started).as_secs_f64(), now_ns(),
            counters.join(","), rates.join(","), o.tau_s);
        if !self.latency_ms.is_empty() {
            self.latency_ms.sort_by(|a, b| a.total_cmp(b));
            let at = |p: f64| self.latency_ms[((self.latency_ms.len() - 1) as f64 * p).round() as usize];
            text += &format!(",\"latency_ms\":{{\"p50\":{:.3},\"p99\":{:.3},\"n\":{}}}", at(0.5), at(0.99),
                             self.latency_ms.len());
        }
        self.latency_ms.clear();
        self.previous = (now, self.counters.clone());
        text + "}"
    }

    fn count(&mut self, name: &'static str, n: u64) { *self.counters.entry(name).or_insert(0) += n; }
}

fn run(o: Options) -> Result<(), String> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst)).map_err(|e| e.to_string())?;
    let err = |e: zenoh::Error| e.to_string();
    let session = zenoh::open(zenoh_config(&o)?).wait().map_err(|e| format!("cannot open the Zenoh session: {e}"))?;
    let (dev, name) = (&o.device, &o.name);
    let input = session.declare_subscriber(format!("imu/{dev}/calibrated")).wait().map_err(err)?;
    let output = session.declare_publisher(format!("imu/{dev}/attitude/{name}")).wait().map_err(err)?;
    let status = session.declare_publisher(format!("imu/{dev}/status/{name}")).encoding(Encoding::APPLICATION_JSON)
        .wait().map_err(err)?;
    let token = session.liveliness().declare_token(format!("imu/{dev}/alive/{name}")).wait().map_err(err)?;
    eprintln!("imubus-external-fuse: imu/{dev}/calibrated -> imu/{dev}/attitude/{name} (complementary, tau {} s)",
              o.tau_s);
    let mut filter = Filter { tau_s: o.tau_s, up: None, t_last_ns: 0 };
    let mut health = Health { started: Instant::now(), counters: BTreeMap::new(), previous: (Instant::now(), BTreeMap::new()),
                              latency_ms: Vec::new() };
    let mut first = true;
    let mut next_report = Instant::now() + Duration::from_secs(1);
    let end = o.duration_s.map(|s| Instant::now() + Duration::from_secs_f64(s));
    while !stop.load(Ordering::SeqCst) && end.map_or(true, |e| Instant::now() < e) {
        if Instant::now() >= next_report {
            next_report += Duration::from_secs(1);
            status.put(health.report(&o, "running")).wait().map_err(err)?;
        }
        let Some(sample) = input.recv_timeout(Duration::from_millis(100)).map_err(err)? else { continue };
        let batch = match decode(&sample.payload().to_bytes()) {
            Ok(batch) => batch,
            Err(e) => {
                health.count("dropped_decode", 1);
                eprintln!("imubus-external-fuse: dropped a payload: {e}");
                continue;
            }
        };
        let mut out: Vec<(&Calibrated, [f64; 3], u32)> = batch.iter()
            .map(|s| { let (up, flags) = filter.step(s); (s, up, flags | (s.flags & PASSED_ON)) }).collect();
        if out.is_empty() {
            continue;
        }
        if first {
            out[0].2 |= RESTART; // this stream begins here
            first = false;
        }
        output.put(encode(&out)).wait().map_err(err)?;
        let now = now_ns();
        health.latency_ms.extend(batch.iter().map(|s| (now - s.t_host_ns) as f64 / 1e6));
        health.count("samples_in", batch.len() as u64);
        health.count("samples_out", out.len() as u64);
    }
    status.put(health.report(&o, "stopped")).wait().map_err(err)?;
    token.undeclare().wait().map_err(err)?;
    session.close().wait().map_err(err)?;
    eprintln!("imubus-external-fuse: stopped: {:?}", health.counters);
    Ok(())
}

fn main() {
    let code = match parse_args() {
        Err(e) => {
            eprintln!("imubus-external-fuse: error: {e} ({USAGE})");
            2
        }
        Ok(o) => match run(o) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("imubus-external-fuse: error: {e}");
                1
            }
        },
    };
    std::process::exit(code);
}
