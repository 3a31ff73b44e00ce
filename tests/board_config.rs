//! The card's own `piflow.toml` (board/raspberrypi3/) and the emulated
//! board's (tests/qemu/): each parses, names the camera as the source and
//! gives the camera settings the emulated board's dataset was made with.
//! A build with the camera (`make mmal-test`) resolves them without a
//! warning; a build without it says why it cannot use the source.

use std::path::Path;

#[cfg(feature = "mmal")]
use piflow::app::source::SourceSpec;
use piflow::app::{config, ConfigFile, Overrides};
use piflow::params::ParamId;

const FILES: [&str; 2] = ["board/raspberrypi3/piflow.toml", "tests/qemu/piflow.toml"];

#[test]
fn the_card_and_the_emulated_board_run_the_camera() {
    for name in FILES {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(name);
        let file = ConfigFile::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(file.source.as_deref(), Some("mmal"), "{name}");
        let (daemon, warnings) = config::resolve(Some(&file), &Overrides::default());
        #[cfg(feature = "mmal")]
        {
            assert!(warnings.is_empty(), "{name}: {warnings:?}");
            assert!(
                matches!(daemon.source, Some(SourceSpec::Mmal(_))),
                "{name}: {:?}",
                daemon.source
            );
        }
        #[cfg(not(feature = "mmal"))]
        {
            assert_eq!(warnings.len(), 1, "{name}: {warnings:?}");
            assert!(warnings[0].contains("no camera support"), "{warnings:?}");
            assert!(daemon.source.is_none(), "{name}");
        }
        let p = daemon.params();
        let camera = (
            p.int(ParamId::ImageWidth),
            p.int(ParamId::ImageHeight),
            p.int(ParamId::CamFps),
        );
        assert_eq!(camera, (480, 480, 30), "{name}");
    }
}
