// Host harness for hw/firmware/vinejax_teensy (see Audio.h here): runs setup(), then
// feeds N synthetic blocks (sample value = f(block, channel, i)) through the sink's
// update() with loop() in between, and writes the USB bytes to stdout.
// Usage: firmware_host N_BLOCKS [STALL_FROM STALL_TO]  (host stops reading: ring overflows)
#include <stdlib.h>

#include "Audio.h"
SerialT Serial;
static audio_block_t g_blocks[8];
static bool g_stall = false;
audio_block_t *AudioStream::receiveReadOnly(int c) { return &g_blocks[c]; }
#include "vinejax_teensy.ino"

int16_t sample_value(uint32_t block, int c, int i) {
  return (int16_t)((block * 131u + (uint32_t)c * 1009u + (uint32_t)i * 7u) & 0xFFFF);
}
int SerialT::availableForWrite() { return g_stall ? 0 : 6144; }

int main(int argc, char **argv) {
  int n = argc > 1 ? atoi(argv[1]) : 10;
  int s0 = argc > 3 ? atoi(argv[2]) : -1, s1 = argc > 3 ? atoi(argv[3]) : -1;
  setup();
  loop();  // host open: STREAM_START INFO
  for (int b = 0; b < n; b++) {
    for (int c = 0; c < 8; c++)
      for (int i = 0; i < AUDIO_BLOCK_SAMPLES; i++) g_blocks[c].data[i] = sample_value(b, c, i);
    sink.update();
    g_stall = (b >= s0 && b < s1);
    loop();
  }
  g_stall = false;
  for (int k = 0; k < 200; k++) loop();
  return 0;
}
