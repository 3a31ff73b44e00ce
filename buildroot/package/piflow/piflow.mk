################################################################################
#
# piflow
#
################################################################################

# Built from the repository that holds this BR2_EXTERNAL tree.
PIFLOW_VERSION = 0.1.0
PIFLOW_SITE = $(BR2_EXTERNAL_PIFLOW_PATH)/..
PIFLOW_SITE_METHOD = local
PIFLOW_LICENSE = MIT or Apache-2.0
PIFLOW_OVERRIDE_SRCDIR_RSYNC_EXCLUSIONS = \
	--exclude target --exclude build --exclude out --exclude .venv \
	--exclude '*.img'

# The cargo infrastructure vendors crates when it downloads a tarball; a
# local source is not downloaded, so vendor here (this step needs network
# access, as every Buildroot download does). The build itself then runs
# with --offline --locked against VENDOR/.
define PIFLOW_VENDOR_CRATES
	if [ ! -d $(@D)/VENDOR ]; then \
		mkdir -p $(@D)/.cargo && \
		cd $(@D) && $(HOST_MAKE_ENV) $(PKG_COMMON_CARGO_ENV) \
			cargo vendor --locked VENDOR > $(@D)/.cargo/config.toml ; \
	fi
endef
PIFLOW_PRE_BUILD_HOOKS += PIFLOW_VENDOR_CRATES

# rpi: the L3GD20H driver on the Pi's I2C and GPIO (rppal); mmal: the
# camera, linked (dynamically: rpi-userland is shared-only) against the
# userland libraries in staging, which Buildroot installs in /usr/lib.
PIFLOW_DEPENDENCIES = rpi-userland
PIFLOW_CARGO_BUILD_OPTS = --bin piflowd --no-default-features --features rpi,mmal
PIFLOW_CARGO_ENV = PIFLOW_MMAL_LIB_DIR=$(STAGING_DIR)/usr/lib

define PIFLOW_INSTALL_TARGET_CMDS
	$(INSTALL) -D -m 0755 $(@D)/target/$(RUSTC_TARGET_NAME)/release/piflowd \
		$(TARGET_DIR)/sbin/piflowd
endef

$(eval $(cargo-package))
