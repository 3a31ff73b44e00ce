include $(sort $(wildcard $(BR2_EXTERNAL_PIFLOW_PATH)/package/*/*.mk))
