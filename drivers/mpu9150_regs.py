"""MPU-9150 (MPU-6050 die) and AK8975 register map: a transcript of the datasheets.

Sources: InvenSense RM-MPU-9150A-00 (register map rev 4.2), PS-MPU-9150A-00 (product
specification rev 4.3), AKM AK8975/AK8975C datasheet; cross-checked with the Linux
``inv_mpu6050`` and ``ak8975`` drivers. Shared by the driver (``drivers.mpu9150``) and the
register-level simulator (``drivers.sim.mpu9150_model``); tests check both against literal
datasheet bytes so a typo here cannot hide.
"""

from __future__ import annotations

# ---- I2C addresses ------------------------------------------------------------------
MPU9150_ADDR = 0x68  # AD0 low
MPU9150_ADDR_ALT = 0x69  # AD0 high
AK8975_ADDR = 0x0C  # behind the MPU's auxiliary bus, visible in bypass mode

# ---- MPU-9150 registers ---------------------------------------------------------------
SMPLRT_DIV = 0x19
CONFIG = 0x1A
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
FIFO_EN = 0x23
INT_PIN_CFG = 0x37
INT_ENABLE = 0x38
INT_STATUS = 0x3A
ACCEL_XOUT_H = 0x3B  # 0x3B..0x40 accel X/Y/Z, big-endian int16
TEMP_OUT_H = 0x41  # 0x41..0x42
GYRO_XOUT_H = 0x43  # 0x43..0x48 gyro X/Y/Z
DATA_BURST_LEN = 14  # ACCEL_XOUT_H .. GYRO_ZOUT_L
USER_CTRL = 0x6A
PWR_MGMT_1 = 0x6B
PWR_MGMT_2 = 0x6C
FIFO_COUNTH = 0x72
FIFO_COUNTL = 0x73
FIFO_R_W = 0x74
WHO_AM_I = 0x75

WHO_AM_I_MPU9150 = 0x68  # same as an MPU-6050: probe the AK8975 to tell them apart
WHO_AM_I_OTHERS = {0x70: "MPU-6500", 0x71: "MPU-9250", 0x73: "MPU-9255", 0x98: "ICM-20689"}

# PWR_MGMT_1
PWR_DEVICE_RESET = 0x80
PWR_SLEEP = 0x40
PWR_CYCLE = 0x20
PWR_TEMP_DIS = 0x08
PWR_CLKSEL_MASK = 0x07
CLKSEL_INTERNAL_8MHZ = 0x00
CLKSEL_PLL_XGYRO = 0x01
PWR_MGMT_1_RESET_VALUE = PWR_SLEEP  # the chip wakes up asleep

# CONFIG
DLPF_CFG_MASK = 0x07
# DLPF_CFG -> (accel bandwidth Hz, gyro bandwidth Hz), register map section 4.3
DLPF_BANDWIDTH_HZ: dict[int, tuple[float, float]] = {
    0: (260.0, 256.0),
    1: (184.0, 188.0),
    2: (94.0, 98.0),
    3: (44.0, 42.0),
    4: (21.0, 20.0),
    5: (10.0, 10.0),
    6: (5.0, 5.0),
    7: (260.0, 3600.0),  # reserved; gyro unfiltered
}
GYRO_OUTPUT_RATE_DLPF_OFF_HZ = 8000.0  # DLPF_CFG 0 or 7
GYRO_OUTPUT_RATE_DLPF_ON_HZ = 1000.0  # DLPF_CFG 1..6
ACCEL_OUTPUT_RATE_HZ = 1000.0  # accel never updates faster than 1 kHz
SMPLRT_DIV_MAX = 255

# GYRO_CONFIG / ACCEL_CONFIG: full-scale select in bits 4:3
FS_SEL_SHIFT = 3
FS_SEL_MASK = 0x18
GYRO_LSB_PER_DPS: dict[int, float] = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
GYRO_FS_SEL: dict[int, int] = {250: 0, 500: 1, 1000: 2, 2000: 3}
ACCEL_LSB_PER_G: dict[int, float] = {2: 16384.0, 4: 8192.0, 8: 4096.0, 16: 2048.0}
ACCEL_AFS_SEL: dict[int, int] = {2: 0, 4: 1, 8: 2, 16: 3}
GYRO_LSB_PER_DPS_BY_SEL = (131.0, 65.5, 32.8, 16.4)
ACCEL_LSB_PER_G_BY_SEL = (16384.0, 8192.0, 4096.0, 2048.0)

# Temperature sensor: degC = raw / 340 + 35 (register map section 4.18)
TEMP_LSB_PER_C = 340.0
TEMP_OFFSET_C = 35.0

# FIFO_EN
FIFO_EN_TEMP = 0x80
FIFO_EN_XG = 0x40
FIFO_EN_YG = 0x20
FIFO_EN_ZG = 0x10
FIFO_EN_ACCEL = 0x08
FIFO_EN_SLV2 = 0x04
FIFO_EN_SLV1 = 0x02
FIFO_EN_SLV0 = 0x01
FIFO_SIZE_BYTES = 1024

# INT_PIN_CFG
INT_PIN_CFG_I2C_BYPASS_EN = 0x02
INT_PIN_CFG_LATCH_INT_EN = 0x20
INT_PIN_CFG_INT_RD_CLEAR = 0x10

# INT_ENABLE / INT_STATUS
INT_DATA_RDY = 0x01
INT_I2C_MST = 0x08
INT_FIFO_OFLOW = 0x10

# USER_CTRL
USER_CTRL_FIFO_EN = 0x40
USER_CTRL_I2C_MST_EN = 0x20
USER_CTRL_I2C_IF_DIS = 0x10
USER_CTRL_FIFO_RESET = 0x04
USER_CTRL_I2C_MST_RESET = 0x02
USER_CTRL_SIG_COND_RESET = 0x01

# Delays (product specification / Linux inv_mpu6050: INV_MPU6050_POWER_UP_TIME etc.)
DEVICE_RESET_DELAY_S = 0.100  # after PWR_MGMT_1.DEVICE_RESET
WAKE_DELAY_S = 0.030  # gyro start-up time after leaving sleep (PS 6.1: 30 ms typ)
FIFO_RESET_DELAY_S = 0.001

# ---- AK8975 registers -----------------------------------------------------------------
AK_WIA = 0x00
AK_INFO = 0x01
AK_ST1 = 0x02
AK_HXL = 0x03  # 0x03..0x08 X/Y/Z little-endian int16
AK_ST2 = 0x09
AK_CNTL = 0x0A
AK_ASTC = 0x0C
AK_I2CDIS = 0x0F
AK_ASAX = 0x10  # 0x10..0x12, fuse ROM
AK_WIA_VALUE = 0x48

AK_ST1_DRDY = 0x01
AK_ST1_DOR = 0x02  # data overrun (AK8975C)
AK_ST2_DERR = 0x04
AK_ST2_HOFL = 0x08

AK_CNTL_POWER_DOWN = 0x00
AK_CNTL_SINGLE = 0x01
AK_CNTL_SELF_TEST = 0x08
AK_CNTL_FUSE_ROM = 0x0F

AK_UT_PER_LSB = 0.3  # 13-bit output, 0.3 uT/LSB
AK_RAW_MAX = 4095  # 13-bit signed range
AK_HOFL_SUM_UT = 4912.0  # |x|+|y|+|z| above this sets HOFL
AK_ASA_OFFSET = 128  # H_adj = H * (ASA + 128) / 256
AK_ASA_DIVISOR = 256
AK_CONVERSION_TYP_S = 0.0073  # single measurement, typical
AK_CONVERSION_MAX_S = 0.009  # single measurement, maximum
AK_MODE_CHANGE_DELAY_S = 0.0001  # wait >= 100 us after a mode change (datasheet 6.3)
