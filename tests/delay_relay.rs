//! A TCP relay that delays every byte it forwards by a fixed time, each way: the multi-host
//! tests' stand-in for `tc netem delay` on kernels built without netem (this project's VMs).
//!
//! `adrl-delay-relay LISTEN TARGET DELAY_MS`: every connection accepted on LISTEN is joined
//! to a new one to TARGET; what one side sends reaches the other DELAY_MS after the relay
//! read it, in order. Unlike netem it delays the bytes, not the packets: TCP on the link
//! itself sees no extra round-trip time, so a window-limited bulk transfer is not slowed
//! as it would be; each message (a step, a parameter blob) arrives DELAY_MS late as with
//! netem. Runs until killed; one line on stderr per connection that fails.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::mpsc;
use std::time::{Duration, Instant};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [listen, target, delay_ms] = args.as_slice() else {
        eprintln!("usage: adrl-delay-relay LISTEN_ADDR TARGET_ADDR DELAY_MS (e.g. 127.0.0.1:17447 10.0.0.1:7447 10)");
        std::process::exit(2);
    };
    let Ok(delay) = delay_ms.parse::<u64>().map(Duration::from_millis) else {
        eprintln!("adrl-delay-relay: DELAY_MS must be a whole number of milliseconds, not {delay_ms:?}");
        std::process::exit(2);
    };
    let listener = TcpListener::bind(listen).unwrap_or_else(|e| {
        eprintln!("adrl-delay-relay: cannot listen on {listen} ({e})");
        std::process::exit(1);
    });
    for inbound in listener.incoming().flatten() {
        match TcpStream::connect(target) {
            Ok(outbound) => join(inbound, outbound, delay),
            Err(e) => eprintln!("adrl-delay-relay: cannot reach {target} ({e}); connection dropped"),
        }
    }
}

/// Both directions of one relayed connection, each on its own pair of threads.
fn join(a: TcpStream, b: TcpStream, delay: Duration) {
    for s in [&a, &b] {
        let _ = s.set_nodelay(true);
    }
    let pairs = [(a.try_clone(), b.try_clone()), (b.try_clone(), a.try_clone())];
    for (from, to) in pairs {
        if let (Ok(from), Ok(to)) = (from, to) {
            forward_delayed(from, to, delay);
        }
    }
}

/// Read `from` as fast as it sends; write each chunk to `to` `delay` after it was read.
/// Closing either side closes the other.
fn forward_delayed(mut from: TcpStream, mut to: TcpStream, delay: Duration) {
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    std::thread::spawn(move || {
        let mut buf = vec![0u8; 64 * 1024];
        while let Ok(n @ 1..) = from.read(&mut buf) {
            if tx.send((Instant::now() + delay, buf[..n].to_vec())).is_err() {
                break;
            }
        }
        let _ = from.shutdown(Shutdown::Both);
    });
    std::thread::spawn(move || {
        for (due, bytes) in rx {
            std::thread::sleep(due.saturating_duration_since(Instant::now()));
            if to.write_all(&bytes).is_err() {
                break;
            }
        }
        let _ = to.shutdown(Shutdown::Both);
    });
}
