// Open-addressing int64 key -> int64 slot table shared by the point kernels (cloud.cpp, pointmap.cpp).
#pragma once
#include <cstddef>
#include <cstdint>
#include <vector>

namespace groundmap {

// Linear probing, power-of-two capacity, at most half full, key and slot side by side: one cache line per
// lookup where std::unordered_map chases a node pointer.
class SlotTable {
 public:
  explicit SlotTable(size_t expected) { reset(expected); }

  void reset(size_t expected) {
    size_t cap = 1024;
    while (cap < 2 * expected) cap <<= 1;
    entries_.assign(cap, Entry{kEmpty, 0});
    mask_ = cap - 1;
    used_ = 0;
  }

  // The slot of key; if absent, inserts next_slot and sets inserted.
  int64_t find_or_insert(int64_t key, int64_t next_slot, bool& inserted) {
    size_t i = hash(key) & mask_;
    while (true) {
      const Entry& e = entries_[i];
      if (e.key == key) {
        inserted = false;
        return e.slot;
      }
      if (e.key == kEmpty) break;
      i = (i + 1) & mask_;
    }
    entries_[i] = Entry{key, next_slot};
    inserted = true;
    if (2 * ++used_ > entries_.size()) grow();
    return next_slot;
  }

 private:
  struct Entry {
    int64_t key;
    int64_t slot;
  };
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
    std::vector<Entry> entries(entries_.size() * 2, Entry{kEmpty, 0});
    const size_t mask = entries.size() - 1;
    for (const Entry& e : entries_) {
      if (e.key == kEmpty) continue;
      size_t i = hash(e.key) & mask;
      while (entries[i].key != kEmpty) i = (i + 1) & mask;
      entries[i] = e;
    }
    entries_.swap(entries);
    mask_ = mask;
  }
  std::vector<Entry> entries_;
  size_t mask_ = 0;
  size_t used_ = 0;
};

}  // namespace groundmap
