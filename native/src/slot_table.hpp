// Open-addressing int64 key -> int64 slot table shared by the point kernels (cloud.cpp, pointmap.cpp).
#pragma once
#include <cstddef>
#include <cstdint>
#include <vector>

namespace groundmap {

// Open-addressing key -> slot table (linear probing, power-of-two capacity, at most half full): one cache line
// per lookup where std::unordered_map chases a node pointer.
class SlotTable {
 public:
  explicit SlotTable(size_t expected) { reset(expected); }

  void reset(size_t expected) {
    size_t cap = 1024;
    while (cap < 2 * expected) cap <<= 1;
    keys_.assign(cap, kEmpty);
    slots_.assign(cap, 0);
    mask_ = cap - 1;
    used_ = 0;
  }

  // The slot of key; if absent, inserts next_slot and sets inserted.
  int64_t find_or_insert(int64_t key, int64_t next_slot, bool& inserted) {
    size_t i = hash(key) & mask_;
    while (true) {
      const int64_t k = keys_[i];
      if (k == key) {
        inserted = false;
        return slots_[i];
      }
      if (k == kEmpty) break;
      i = (i + 1) & mask_;
    }
    keys_[i] = key;
    slots_[i] = next_slot;
    inserted = true;
    if (2 * ++used_ > keys_.size()) grow();
    return next_slot;
  }

 private:
  static constexpr int64_t kEmpty = -1;  // packed keys are >= 0
  static size_t hash(int64_t key) {  // splitmix64's finaliser: every key bit reaches the low (index) bits
    uint64_t x = static_cast<uint64_t>(key);
    x ^= x >> 30;
    x *= 0xbf58476d1ce4e5b9ull;
    x ^= x >> 27;
    x *= 0x94d049bb133111ebull;
    return static_cast<size_t>(x ^ (x >> 31));
  }
  void grow() {
    std::vector<int64_t> keys(keys_.size() * 2, kEmpty);
    std::vector<int64_t> slots(keys.size(), 0);
    const size_t mask = keys.size() - 1;
    for (size_t j = 0; j < keys_.size(); ++j) {
      if (keys_[j] == kEmpty) continue;
      size_t i = hash(keys_[j]) & mask;
      while (keys[i] != kEmpty) i = (i + 1) & mask;
      keys[i] = keys_[j];
      slots[i] = slots_[j];
    }
    keys_.swap(keys);
    slots_.swap(slots);
    mask_ = mask;
  }
  std::vector<int64_t> keys_;
  std::vector<int64_t> slots_;
  size_t mask_ = 0;
  size_t used_ = 0;
};

}  // namespace groundmap
