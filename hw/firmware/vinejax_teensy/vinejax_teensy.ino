// vinejax_teensy.ino - synchronized multi-microphone capture for vinejax (TMAP v1 over USB).
//
// Board: Teensy 4.1 (also 4.0). Tools > USB Type: "Serial" (or "Dual Serial", then set
// VJX_PORT to SerialUSB1 so text logs on Serial can never corrupt the binary stream).
// Needs the Teensy Audio Library (ships with Teensyduino).
//
// Audio path: ONE I2S port (SAI1) with several RX data pins, so every channel is
// sampled on the same BCLK/LRCLK frame: AudioInputI2SHex (6 ch: pins 8, 6, 9) or
// AudioInputI2SOct (8 ch: + pin 32). BCLK = pin 21, LRCLK = pin 20, 44100 Hz exactly
// (AUDIO_SAMPLE_RATE_EXACT on Teensy 4), 16-bit samples (the Audio library keeps the
// top 16 of the ICS-43434's 24 bits). See hw/WIRING.md.
//
// Data path: a custom AudioStream sink (TmapSink) with N inputs takes block k of ALL
// channels in one update() and copies them, interleaved, into one ring slot stamped
// with the block counter. A full ring drops the block (counted, DISCONT on the next
// packet): channels can never misalign. loop() sends ring slots as TMAP packets only
// when Serial.availableForWrite() can take a whole packet, so the USB write never
// waits (Teensy's usb_serial_write() would otherwise spin up to 120 ms and then
// truncate). Streaming runs while the host holds the port open (DTR asserted);
// every (re)open starts with an INFO packet flagged STREAM_START, then an INFO
// heartbeat every second. Host commands (one byte): 'I' = send INFO now.
//
// Packet layout: hw/PROTOCOL.md, packing code: hw/include/tmap.h (shared with the
// host test). Copy (or symlink) hw/include/tmap.h next to this sketch before building:
//   cp hw/include/tmap.h hw/firmware/vinejax_teensy/
//
// STATUS: written against the Audio library and Teensy core sources cited in
// /work/shared/notes/teensy.md; not compiled or run on hardware in this repository.
// Bring-up checklist: hw/README.md.

#include <Audio.h>

#include "tmap.h"

// ---------------------------------------------------------------- configuration
#ifndef VJX_CHANNELS
#define VJX_CHANNELS 5  // 5..8; channel k = Hex/Oct output k (see WIRING.md)
#endif
#ifndef VJX_PORT
#define VJX_PORT Serial  // SerialUSB1 with USB Type "Dual Serial"
#endif
#define VJX_RING_BLOCKS 128  // 128 x 2.9 ms = 371 ms of host stall absorbed
#define VJX_FIRMWARE "vinejax-teensy-1"

#if VJX_CHANNELS < 1 || VJX_CHANNELS > 8
#error "VJX_CHANNELS must be 1..8"
#endif

#if VJX_CHANNELS <= 6
AudioInputI2SHex i2sIn;  // outputs 0..5: pin 8 L/R, pin 6 L/R, pin 9 L/R
#else
AudioInputI2SOct i2sIn;  // outputs 0..7: + pin 32 L/R
#endif

static const uint32_t kPayload = AUDIO_BLOCK_SAMPLES * VJX_CHANNELS * 2;  // S16
static const uint32_t kPacket = TMAP_PACKET_LEN(kPayload);
static_assert(kPacket <= 6144, "a packet must fit availableForWrite()'s 6144-byte ceiling");

// ---------------------------------------------------------------- the ring
struct Slot {
  uint32_t block;  // block counter: sample_index = block * AUDIO_BLOCK_SAMPLES
  uint8_t flags;   // TMAP_FLAG_DISCONT / TMAP_FLAG_CLIP
  int16_t data[AUDIO_BLOCK_SAMPLES * VJX_CHANNELS];  // sample-major interleave
};

DMAMEM static Slot ring[VJX_RING_BLOCKS];
static volatile uint32_t ringHead = 0;  // written by the audio ISR
static volatile uint32_t ringTail = 0;  // written by loop()
static volatile uint32_t blockCounter = 0;
static volatile uint32_t lostBlocks = 0;  // total, reported in INFO
static volatile bool pendingDiscont = false;
static volatile bool streaming = false;

class TmapSink : public AudioStream {
 public:
  TmapSink() : AudioStream(VJX_CHANNELS, inputQueueArray) {}

  // Runs in the audio software interrupt, once per 128-sample block, after the
  // I2S input object has transmitted block k of every channel.
  void update(void) override {
    audio_block_t *in[VJX_CHANNELS];
    bool complete = true;
    for (int c = 0; c < VJX_CHANNELS; c++) {
      in[c] = receiveReadOnly(c);
      if (in[c] == NULL) complete = false;  // audio memory starvation
    }
    uint32_t block = blockCounter++;
    uint32_t head = ringHead;
    uint32_t next = (head + 1) % VJX_RING_BLOCKS;
    if (!streaming || !complete || next == ringTail) {
      if (streaming) {
        lostBlocks++;
        pendingDiscont = true;
      }
    } else {
      Slot &s = ring[head];
      s.block = block;
      uint8_t flags = pendingDiscont ? TMAP_FLAG_DISCONT : 0;
      int16_t *d = s.data;
      for (int i = 0; i < AUDIO_BLOCK_SAMPLES; i++) {
        for (int c = 0; c < VJX_CHANNELS; c++) {
          int16_t v = in[c]->data[i];
          if (v == 32767 || v == -32768) flags |= TMAP_FLAG_CLIP;
          *d++ = v;
        }
      }
      s.flags = flags;
      pendingDiscont = false;
      ringHead = next;
    }
    for (int c = 0; c < VJX_CHANNELS; c++) {
      if (in[c]) release(in[c]);
    }
  }

 private:
  audio_block_t *inputQueueArray[VJX_CHANNELS];
};

TmapSink sink;
AudioConnection *patch[VJX_CHANNELS];

// ---------------------------------------------------------------- transmit
static uint8_t pkt[kPacket];
static uint8_t infoPkt[TMAP_PACKET_LEN(512)];
static uint32_t seq = 0;
static uint32_t lastInfoMs = 0;
static bool startFlag = false;

static void sendInfo() {
  char json[512];
  int n = snprintf(json, sizeof json,
                   "{\"firmware\":\"%s\",\"sample_rate\":%lu,\"block_samples\":%d,"
                   "\"n_channels\":%d,\"sample_format\":\"S16\",\"input\":\"%s\","
                   "\"channel_map\":\"pin8L,pin8R,pin6L,pin6R,pin9L,pin9R,pin32L,pin32R\","
                   "\"ring_blocks\":%d,\"lost_blocks\":%lu,\"audio_memory_max\":%d}",
                   VJX_FIRMWARE, (unsigned long)AUDIO_SAMPLE_RATE_EXACT, AUDIO_BLOCK_SAMPLES,
                   VJX_CHANNELS, VJX_CHANNELS <= 6 ? "AudioInputI2SHex" : "AudioInputI2SOct",
                   VJX_RING_BLOCKS, (unsigned long)lostBlocks, AudioMemoryUsageMax());
  if (n < 0 || n >= (int)sizeof json) return;
  tmap_header_t h;
  memset(&h, 0, sizeof h);
  h.msg_type = TMAP_INFO;
  h.flags = startFlag ? TMAP_FLAG_STREAM_START : 0;
  h.seq = seq;
  h.sample_index = (uint64_t)blockCounter * AUDIO_BLOCK_SAMPLES;
  h.t_us = micros();
  h.payload_len = (uint32_t)n;
  size_t len = tmap_pack(infoPkt, sizeof infoPkt, &h, json);
  if (len == 0 || VJX_PORT.availableForWrite() < (int)len) return;  // try again later
  VJX_PORT.write(infoPkt, len);
  seq++;
  startFlag = false;
  lastInfoMs = millis();
}

static bool sendBlock() {
  if (ringTail == ringHead) return false;
  if (VJX_PORT.availableForWrite() < (int)kPacket) return false;  // never block
  const Slot &s = ring[ringTail];
  tmap_header_t h;
  h.msg_type = TMAP_AUDIO;
  h.flags = s.flags;
  h.seq = seq;
  h.sample_index = (uint64_t)s.block * AUDIO_BLOCK_SAMPLES;
  h.t_us = micros();
  h.sample_rate = (uint32_t)AUDIO_SAMPLE_RATE_EXACT;
  h.payload_len = kPayload;
  h.n_samples = AUDIO_BLOCK_SAMPLES;
  h.n_channels = VJX_CHANNELS;
  h.sample_format = TMAP_S16;
  // Little-endian Cortex-M7: the int16 ring data is already the wire layout.
  memcpy(pkt + TMAP_HEADER_LEN, s.data, kPayload);
  size_t len = tmap_pack(pkt, sizeof pkt, &h, NULL);
  ringTail = (ringTail + 1) % VJX_RING_BLOCKS;
  if (len == 0) return false;
  VJX_PORT.write(pkt, len);
  seq++;
  return true;
}

// ---------------------------------------------------------------- setup / loop
void setup() {
  AudioMemory(64);  // the sink holds nothing: a few blocks in flight are enough
  for (int c = 0; c < VJX_CHANNELS; c++) patch[c] = new AudioConnection(i2sIn, c, sink, c);
  VJX_PORT.begin(115200);  // baud ignored on USB
  pinMode(LED_BUILTIN, OUTPUT);
}

void loop() {
  bool hostOpen = (bool)VJX_PORT && VJX_PORT.dtr();
  if (hostOpen && !streaming) {
    __disable_irq();
    ringTail = ringHead;  // start fresh
    pendingDiscont = true;
    streaming = true;
    __enable_irq();
    startFlag = true;
    lastInfoMs = 0;
    digitalWriteFast(LED_BUILTIN, HIGH);
  } else if (!hostOpen && streaming) {
    streaming = false;
    digitalWriteFast(LED_BUILTIN, LOW);
  }
  if (!streaming) return;
  while (VJX_PORT.available() > 0) {
    if (VJX_PORT.read() == 'I') lastInfoMs = 0;
  }
  if (startFlag || lastInfoMs == 0 || millis() - lastInfoMs >= 1000) sendInfo();
  if (startFlag) return;  // STREAM_START goes out first
  for (int k = 0; k < 4 && sendBlock(); k++) {
  }
}
