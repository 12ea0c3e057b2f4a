#pragma once
// Minimal host-side stand-ins for the Teensy core + Audio library, just enough to
// compile hw/firmware/vinejax_teensy on a PC (tests/test_hw_firmware.py). Not a simulator
// of the hardware: blocks are injected by calling the sink's update() directly.
#include <stdint.h>
#include <stddef.h>
#include <stdio.h>
#include <string.h>
#define AUDIO_BLOCK_SAMPLES 128
#define AUDIO_SAMPLE_RATE_EXACT 44100.0f
#define DMAMEM
#define LED_BUILTIN 13
#define OUTPUT 1
#define HIGH 1
#define LOW 0
struct audio_block_t { int16_t data[AUDIO_BLOCK_SAMPLES]; };
class AudioStream { public: AudioStream(int n, audio_block_t **q) { (void)n; (void)q; }
  virtual void update(void) = 0; virtual ~AudioStream() {}
 protected: audio_block_t *receiveReadOnly(int c); void release(audio_block_t *b) { (void)b; } };
class AudioInputI2SHex : public AudioStream { public: AudioInputI2SHex() : AudioStream(0, NULL) {} void update(void) override {} };
class AudioInputI2SOct : public AudioStream { public: AudioInputI2SOct() : AudioStream(0, NULL) {} void update(void) override {} };
class AudioConnection { public: AudioConnection(AudioStream &a, int x, AudioStream &b, int y) { (void)a; (void)x; (void)b; (void)y; } };
inline void AudioMemory(int n) { (void)n; }
inline int AudioMemoryUsageMax() { return 0; }
struct SerialT { void begin(long) {} explicit operator bool() { return true; } bool dtr() { return true; }
  int availableForWrite(); size_t write(const uint8_t *b, size_t n) { return fwrite(b, 1, n, stdout); }
  int available() { return 0; } int read() { return -1; } };
extern SerialT Serial;
inline uint32_t millis() { static uint32_t t = 1; return t += 3; }
inline uint32_t micros() { return millis() * 1000u; }
inline void pinMode(int, int) {} inline void digitalWriteFast(int, int) {}
inline void __disable_irq() {} inline void __enable_irq() {}
