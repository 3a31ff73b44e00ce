//! The SC16IS752 driver and byte-stream port against the register model.

use embedded_hal::spi::{ErrorType, Operation, SpiDevice};
use piflow::drivers::sc16is752::{reg, Channel, Error, Sc16is752, DEFAULT_XTAL_HZ};
use piflow::platform::bridge::{BridgePort, BridgeSpec};
use piflow::sim::chips::sc16is752::Sc16is752Model;
use std::io::{ErrorKind, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn uart(model: &Sc16is752Model, channel: Channel) -> Sc16is752<Sc16is752Model> {
    Sc16is752::new(model.clone(), channel, DEFAULT_XTAL_HZ)
}

#[test]
fn init_sequence_programs_8n1_divisor_fifo_and_rx_interrupt() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let divisor = uart(&model, Channel::A).init(115_200, true).unwrap();
    assert_eq!((divisor.prescaler, divisor.divisor), (1, 8));
    assert_eq!(
        model.register_writes(),
        vec![
            (0, reg::SPR, 0x5A),
            (0, reg::SPR, 0xA5),
            (0, reg::LCR, 0xBF),
            (0, reg::EFR, 0x10),
            (0, reg::LCR, 0x03),
            (0, reg::MCR, 0x00),
            (0, reg::LCR, 0x83),
            (0, reg::DLL, 0x08),
            (0, reg::DLH, 0x00),
            (0, reg::LCR, 0x03),
            (0, reg::IIR_FCR, 0x07),
            (0, reg::IER, 0x01),
        ]
    );
    assert_eq!(model.line_config(0), (0x03, 0x07, 0x01));
    assert_eq!(model.baud(0), Some(115_200.0));
}

#[test]
fn the_programmed_baud_rate_matches_the_request() {
    for baud in [57_600u32, 115_200, 921_600, 9_600, 300] {
        let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
        uart(&model, Channel::B).init(baud, false).unwrap();
        let programmed = model.baud(1).unwrap();
        assert!(
            (programmed / baud as f64 - 1.0).abs() < 1e-9,
            "{baud}: {programmed}"
        );
        assert_eq!(model.baud(0), None, "channel A untouched");
    }
    // 10 baud needs a divisor of 92160, beyond 16 bits without the ÷4 prescaler.
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let d = uart(&model, Channel::A).init(10, false).unwrap();
    assert_eq!(d.prescaler, 4);
    assert!((model.baud(0).unwrap() - 10.0).abs() < 1e-9);
    let err = uart(&model, Channel::A).init(3_000_000, false).unwrap_err();
    assert!(matches!(err, Error::Baud(_)));
}

#[test]
fn transmit_is_bounded_by_txlvl() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let mut u = uart(&model, Channel::A);
    u.init(921_600, false).unwrap();
    let data: Vec<u8> = (0..100u8).collect();
    assert_eq!(u.tx_space().unwrap(), 64);
    assert_eq!(u.write(&data).unwrap(), 64);
    assert_eq!(u.tx_space().unwrap(), 0);
    assert_eq!(u.write(&data[64..]).unwrap(), 0);
    model.transmit(0, 40);
    assert_eq!(u.tx_space().unwrap(), 40);
    assert_eq!(u.write(&data[64..]).unwrap(), 36);
    model.transmit(0, 100);
    assert_eq!(model.sent(0), data);
}

#[test]
fn receive_uses_rxlvl_and_raises_the_interrupt() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let mut u = uart(&model, Channel::A);
    u.init(115_200, true).unwrap();
    assert!(!u.interrupt_pending().unwrap());
    let incoming: Vec<u8> = (0..30u8).map(|b| b.wrapping_mul(7)).collect();
    model.receive(0, &incoming);
    assert_eq!(u.rx_level().unwrap(), 30);
    assert!(u.interrupt_pending().unwrap() && model.irq_asserted());
    let mut buf = [0u8; 16];
    assert_eq!(u.read(&mut buf).unwrap(), 16);
    assert_eq!(&buf[..], &incoming[..16]);
    assert_eq!(u.read(&mut buf).unwrap(), 14);
    assert_eq!(&buf[..14], &incoming[16..]);
    assert!(!u.interrupt_pending().unwrap() && !model.irq_asserted());
    assert_eq!(u.read(&mut buf).unwrap(), 0);
    assert_eq!(u.counters().overruns, 0);
}

#[test]
fn rx_overrun_is_counted() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let mut u = uart(&model, Channel::A);
    u.init(115_200, false).unwrap();
    let incoming: Vec<u8> = (0..70u8).collect();
    model.receive(0, &incoming);
    let mut buf = [0u8; 128];
    assert_eq!(u.read(&mut buf).unwrap(), 64);
    assert_eq!(&buf[..64], &incoming[..64]);
    assert_eq!(u.counters().overruns, 1);
    assert_eq!(u.read(&mut buf).unwrap(), 0);
    assert_eq!(u.counters().overruns, 1, "LSR clears on read");
}

#[test]
fn the_two_channels_are_independent() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let mut a = uart(&model, Channel::A);
    let mut b = uart(&model, Channel::B);
    a.init(115_200, false).unwrap();
    b.init(57_600, false).unwrap();
    model.receive(1, b"to B");
    let mut buf = [0u8; 8];
    assert_eq!(a.read(&mut buf).unwrap(), 0);
    assert_eq!(b.read(&mut buf).unwrap(), 4);
    assert_eq!(&buf[..4], b"to B");
    assert_eq!(model.baud(0), Some(115_200.0));
    assert_eq!(model.baud(1), Some(57_600.0));
}

/// An SPI device with nothing on it: MISO floats high.
struct NoChip;
impl ErrorType for NoChip {
    type Error = embedded_hal::spi::ErrorKind;
}
impl SpiDevice for NoChip {
    fn transaction(&mut self, operations: &mut [Operation<'_, u8>]) -> Result<(), Self::Error> {
        for op in operations {
            if let Operation::Read(buf) = op {
                buf.fill(0xFF);
            }
        }
        Ok(())
    }
}

#[test]
fn absent_chip_and_spi_failures_are_errors() {
    let err = Sc16is752::new(NoChip, Channel::A, DEFAULT_XTAL_HZ)
        .init(115_200, false)
        .unwrap_err();
    assert_eq!(err, Error::NotResponding);
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    model.set_failing(true);
    assert!(matches!(
        uart(&model, Channel::A).init(115_200, false),
        Err(Error::Spi(_))
    ));
}

#[test]
fn the_port_is_a_byte_stream_both_ways() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let mut port = BridgePort::open(
        model.clone(),
        Channel::A,
        DEFAULT_XTAL_HZ,
        921_600,
        Duration::from_millis(200),
    )
    .unwrap();
    // A wire that shifts bytes out as a UART would.
    let running = Arc::new(AtomicBool::new(true));
    let wire = {
        let (model, running) = (model.clone(), running.clone());
        std::thread::spawn(move || {
            while running.load(Ordering::Relaxed) {
                model.transmit(0, 8);
                std::thread::sleep(Duration::from_micros(200));
            }
        })
    };
    let message: Vec<u8> = (0..1000u32).map(|i| (i * 31 % 251) as u8).collect();
    port.write_all(&message).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    running.store(false, Ordering::Relaxed);
    wire.join().unwrap();
    model.transmit(0, 64);
    assert_eq!(model.sent(0), message);

    let mut buf = [0u8; 32];
    let err = port.read(&mut buf).unwrap_err();
    assert_eq!(err.kind(), ErrorKind::TimedOut);
    model.receive(0, b"\xfd\x09mavlink");
    let n = port.read(&mut buf).unwrap();
    assert_eq!(&buf[..n], b"\xfd\x09mavlink");
}

#[test]
fn the_port_waits_on_the_irq_line() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let mut port = BridgePort::open(
        model.clone(),
        Channel::A,
        DEFAULT_XTAL_HZ,
        115_200,
        Duration::from_millis(500),
    )
    .unwrap()
    .with_irq(Box::new(model.irq()));
    let sender = {
        let model = model.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            model.receive(0, b"hello");
        })
    };
    let mut buf = [0u8; 16];
    let n = port.read(&mut buf).unwrap();
    sender.join().unwrap();
    assert_eq!(&buf[..n], b"hello");
}

#[test]
fn split_halves_work_from_two_threads_and_the_reader_stops() {
    let model = Sc16is752Model::new(DEFAULT_XTAL_HZ);
    let port = BridgePort::open(
        model.clone(),
        Channel::A,
        DEFAULT_XTAL_HZ,
        921_600,
        Duration::from_millis(100),
    )
    .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (mut reader, mut writer) = port.split(stop.clone());
    let wire = {
        let (model, stop) = (model.clone(), stop.clone());
        std::thread::spawn(move || {
            // Loop back: whatever is sent comes back in.
            while !stop.load(Ordering::Relaxed) {
                let before = model.sent(0).len();
                model.transmit(0, 16);
                let sent = model.sent(0);
                model.receive(0, &sent[before..]);
                std::thread::sleep(Duration::from_micros(300));
            }
        })
    };
    let message: Vec<u8> = (0..600u32).map(|i| (i % 253) as u8).collect();
    let sender = std::thread::spawn(move || {
        for chunk in message.chunks(100) {
            assert_eq!(writer.write(chunk).unwrap(), chunk.len());
        }
        message
    });
    let mut received = Vec::new();
    let mut buf = [0u8; 64];
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while received.len() < 600 && std::time::Instant::now() < deadline {
        let n = reader.read(&mut buf).unwrap();
        received.extend_from_slice(&buf[..n]);
    }
    let message = sender.join().unwrap();
    assert_eq!(received, message);
    stop.store(true, Ordering::Relaxed);
    assert_eq!(reader.read(&mut buf).unwrap(), 0);
    wire.join().unwrap();
}

#[test]
fn link_specifications_parse_with_defaults_and_clear_errors() {
    let spec = BridgeSpec::parse("sc16is752:/dev/spidev1.0").unwrap();
    assert_eq!(
        (spec.spidev.as_str(), spec.baud, spec.channel),
        ("/dev/spidev1.0", 115_200, Channel::A)
    );
    assert_eq!(spec.irq, None);
    let spec = BridgeSpec::parse("sc16is752:/dev/spidev0.1:921600:B:24").unwrap();
    assert_eq!((spec.baud, spec.channel), (921_600, Channel::B));
    assert_eq!(spec.irq.as_ref().map(|l| l.line), Some(24));
    // Display gives back a specification that parses to the same thing.
    assert_eq!(BridgeSpec::parse(&spec.to_string()).unwrap(), spec);
    let spec = BridgeSpec::parse("sc16is752:/dev/spidev1.0:115200:A:/dev/gpiochip2:5").unwrap();
    let irq = spec.irq.as_ref().unwrap();
    assert_eq!((irq.chip.as_str(), irq.line), ("/dev/gpiochip2", 5));
    assert_eq!(BridgeSpec::parse(&spec.to_string()).unwrap(), spec);
    for bad in [
        "serial:/dev/ttyS0",
        "sc16is752:",
        "sc16is752:/dev/spidev1.0:fast",
        "sc16is752:/dev/spidev1.0:115200:C",
        "sc16is752:/dev/spidev1.0:3000000",
        "sc16is752:/dev/spidev1.0:115200:A:irq",
        "sc16is752:/dev/spidev1.0:115200:A:24:extra",
    ] {
        let err = BridgeSpec::parse(bad).unwrap_err();
        assert!(
            err.contains(bad) || err.contains("not an sc16is752"),
            "{bad}: {err}"
        );
    }
}

#[test]
fn sc16is752_is_a_link_kind() {
    use piflow::link::transport::{open, LinkUrl};
    let url: LinkUrl = "sc16is752:/dev/spidev1.0:921600:B".parse().unwrap();
    let LinkUrl::Sc16is752(spec) = &url else {
        panic!("{url:?}");
    };
    assert_eq!((spec.baud, spec.channel), (921_600, Channel::B));
    assert_eq!(url.to_string().parse::<LinkUrl>().unwrap(), url);
    assert!("sc16is752:/dev/spidev1.0:fast".parse::<LinkUrl>().is_err());
    // A missing spidev (or a build without SPI support) is an error, not a crash.
    let missing: LinkUrl = "sc16is752:/dev/piflow-no-spidev9.9".parse().unwrap();
    let err = open(&missing, 115_200, Arc::new(AtomicBool::new(false)))
        .err()
        .expect("cannot open");
    assert!(
        err.to_string().contains("/dev/piflow-no-spidev9.9"),
        "{err}"
    );
}
