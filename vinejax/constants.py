"""Physical constants shared by every module (no imports: the CLI reads them without JAX)."""

#: speed of sound in air at about 20 degrees C (m/s): the paper's value, used by every
#: delay model, simulator and check in the package
SPEED_OF_SOUND = 343.0
