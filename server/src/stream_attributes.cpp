#include "stream_attributes.h"

#include <algorithm>
#include <string>
#include <vector>

#include "mps/attribute_details.h"
#include "mps/error.h"
#include "mps/wire/codec.h"
#include "mps/wire/detail_attributes.h"
#include "mps/wire/convert.h"

namespace mps::server {
namespace {

// Most attribute_bits a stream may ask for (the rANS tables grow with 2^bits, see
// kMaxQuantizationBits).
constexpr int kMaxAttributeBits = kMaxQuantizationBits;
// Draco speed of points levels that carry channels: draco_encoder's -cl 7.
constexpr int kAttributeSpeed = 3;

std::string channel_list(const PointAttributes& channels) {
  std::string out;
  for (const PointAttribute& a : channels) out += (out.empty() ? "" : ", ") + a.name;
  return out.empty() ? "none" : out;
}

void add_once(std::vector<std::string>& names, const std::string& name) {
  if (std::find(names.begin(), names.end(), name) == names.end()) names.push_back(name);
}

// The channels the selection names, in the model's order.
std::vector<std::string> selected_channels(const PointAttributes& channels,
                                           const v1::StreamLevelsRequest& request,
                                           bool* normals) {
  std::vector<std::string> named;
  bool all = false;
  for (const std::string& name : request.attributes()) {
    if (name == "all") {
      all = true;
    } else if (name == "normals") {
      *normals = true;
    } else if (name == "positions") {
      // Always sent.
    } else {
      const std::string channel = name == "colors" ? std::string(kColorAttribute) : name;
      if (find_attribute(channels, channel) == nullptr) {
        throw InvalidInput("attribute '" + name +
                           "' is not in this hierarchy (its channels: " + channel_list(channels) +
                           "; also positions, normals, all)");
      }
      add_once(named, channel);
    }
  }
  if (all) *normals = true;
  std::vector<std::string> out;
  for (const PointAttribute& a : channels) {
    if (all || std::find(named.begin(), named.end(), a.name) != named.end()) out.push_back(a.name);
  }
  return out;
}

}  // namespace

void plan_attributes(const Model& model, const v1::StreamLevelsRequest& request,
                     StreamPlan& plan) {
  const int bits = int(request.attribute_bits());
  if (bits < 0 || bits > kMaxAttributeBits) {
    throw InvalidInput("attribute bits must be in 0.." + std::to_string(kMaxAttributeBits) +
                       " (0: float channels exact)");
  }
  if (request.attributes().empty()) return;
  bool normals = false;
  const std::vector<std::string> channels =
      selected_channels(model.hierarchy().base.attributes, request, &normals);
  if (normals && request.positions_only()) {
    throw InvalidInput("attributes name normals, but positions_only leaves them out");
  }
  // Details mode synthesizes from the normals of the levels it sends as points.
  if (plan.mode == v1::TRANSFER_MODE_POINTS) plan.points.with_normals = normals;
  if (channels.empty()) return;
  if (plan.points_encoding != v1::LEVEL_ENCODING_DRACO) {
    throw InvalidInput("attribute channels travel in LEVEL_ENCODING_DRACO only; raw encodings "
                       "carry positions and normals (select positions, normals)");
  }
  if (plan.grouped_details) {
    throw InvalidInput("attribute channels travel in details mode only with the details in their "
                       "order (lossless, or without any_order): grouped details are fitted to "
                       "the client's levels, not the stored ones the residuals build on");
  }
  plan.points.attributes = channels;
  // Draco's kd-tree coder (any_order) codes colour far better at lower speeds: office1-rgb at
  // draco_encoder -qp 14 -cl 5 took 1.31 MB, at -cl 7 (speed 3) 0.99 MB. Streams with channels
  // take speed 3; streams without keep theirs (and their bytes).
  plan.points.speed = std::min(plan.points.speed, kAttributeSpeed);
  // Details mode rebuilds the channels from the base level's values exactly: they travel exact.
  plan.points.attribute_bits = plan.mode == v1::TRANSFER_MODE_POINTS ? bits : 0;
}

std::string detail_attribute_block(const Model& model, const StreamPlan& plan, int level,
                                   std::string_view tuples) {
  const auto selected = [&](const PointAttributes& all) {
    PointAttributes out;
    for (const std::string& name : plan.points.attributes) out.push_back(*find_attribute(all, name));
    return out;
  };
  const PointAttributes coarse = selected(model.level(level - 1).attributes);
  const PointAttributes fine = selected(model.level(level).attributes);
  // The client interpolates with the betas it decodes (quantized ones, in a quantized stream).
  const DetailLevel decoded = wire::decode_details(tuples, model.point_count(level - 1));
  return wire::encode_attribute_residuals(attribute_residuals(coarse, fine, decoded),
                                          attribute_layout(fine), decoded.size());
}

std::string attributes_key(const std::vector<std::string>& names) {
  std::string key = " +attributes";
  for (const std::string& name : names) key += " " + name;
  return key;
}

void header_attributes(const Model& model, const StreamPlan& plan, v1::StreamHeader* header) {
  for (const std::string& name : plan.points.attributes) {
    wire::to_proto(*find_attribute(model.hierarchy().base.attributes, name),
                   header->add_attributes());
  }
}

}  // namespace mps::server
