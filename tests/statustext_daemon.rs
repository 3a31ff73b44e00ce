//! STATUSTEXT from the running daemon under a flood of bad requests: at
//! most a burst and then a few per second, what is dropped counted and
//! told, and a repeated text sent once followed by how often it came.

#[path = "common/udp.rs"]
mod udp;
use mavlink::dialects::common::{MavMessage, MavParamType, PARAM_SET_DATA};
use mavlink::{MavHeader, MavlinkReader};
use piflow::app::{config, run_daemon, Overrides};
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Everything received within `seconds`: STATUSTEXT texts (chunks) and the
/// largest TX_ST_DROP reported.
fn listen(socket: &UdpSocket, seconds: f64) -> (Vec<String>, i32) {
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let (mut texts, mut dropped) = (Vec::new(), 0);
    let mut datagram = [0u8; 2048];
    while Instant::now() < end {
        let Ok(n) = socket.recv(&mut datagram) else {
            continue;
        };
        let mut reader = MavlinkReader::new(&datagram[..n]);
        while let Ok((_, message)) = reader.read_any_message::<MavMessage>() {
            match message {
                MavMessage::STATUSTEXT(s) => {
                    let text: Vec<u8> = s.text.iter().copied().take_while(|&b| b != 0).collect();
                    texts.push(String::from_utf8_lossy(&text).into_owned());
                }
                MavMessage::NAMED_VALUE_INT(v) if v.name.to_str() == Ok("TX_ST_DROP") => {
                    dropped = dropped.max(v.value);
                }
                _ => {}
            }
        }
    }
    (texts, dropped)
}

fn set_unknown(socket: &UdpSocket, to: SocketAddr, name: &str) {
    let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: 1.0,
        target_system: 81,
        target_component: 50,
        param_id: name.into(),
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
    });
    let header = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let mut frame = Vec::new();
    mavlink::write_v2_msg(&mut frame, header, &set).unwrap();
    socket.send_to(&frame, to).unwrap();
    // Paced so that the request queue holds them all.
    std::thread::sleep(Duration::from_micros(500));
}

#[test]
fn a_flood_of_bad_requests_gives_a_few_statustexts_per_second() {
    let (socket, port) = udp::listener(Duration::from_millis(50));
    let overrides = Overrides {
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(30)),
        params: vec!["LINK_STAT_PER=1".into()],
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let stop = Arc::new(AtomicBool::new(false));
    let daemon = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || run_daemon(&daemon_config, &[], &stop))
    };
    let mut datagram = [0u8; 2048];
    let (_, daemon_at) = socket.recv_from(&mut datagram).expect("daemon is up");
    listen(&socket, 0.5);

    // 1000 different bad requests within about a second.
    for i in 0..1000 {
        set_unknown(&socket, daemon_at, &format!("NO_SUCH_{i}"));
    }
    let (texts, dropped) = listen(&socket, 3.0);
    let unknown = texts
        .iter()
        .filter(|t| t.starts_with("unknown parameter"))
        .count();
    assert!(unknown <= 20, "{unknown} sent: {texts:?}");
    assert!(unknown >= 8, "the burst goes through: {texts:?}");
    let told: i32 = texts
        .iter()
        .filter_map(|t| t.strip_suffix(" STATUSTEXT dropped (rate limit)"))
        .map(|n| n.parse::<i32>().unwrap())
        .sum();
    println!("{unknown} of 1000 sent, {told} told as dropped, TX_ST_DROP {dropped}");
    assert!(told > 900, "the drops are told: {texts:?}");
    assert!(dropped >= told, "TX_ST_DROP {dropped}, told {told}");

    // The same bad request 200 times: one text, then how often it came.
    listen(&socket, 2.0);
    for _ in 0..200 {
        set_unknown(&socket, daemon_at, "NO_SUCH");
    }
    let (texts, _) = listen(&socket, 3.0);
    stop.store(true, Ordering::Relaxed);
    let same = texts
        .iter()
        .filter(|t| *t == "unknown parameter NO_SUCH")
        .count();
    assert_eq!(same, 1, "{texts:?}");
    assert!(
        texts.iter().any(|t| t == "(repeated 199 times)"),
        "{texts:?}"
    );
    assert!(daemon.join().unwrap().is_ok());
}
