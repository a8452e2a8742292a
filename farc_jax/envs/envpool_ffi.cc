// Pool-independent XLA FFI targets for envpool's send and recv (see envpool_xla.py).
//
// envpool registers one FFI target per pool, named after the Python object's id, and its handler
// reads the pool's pointer from an attribute named "handle": both are constants of the compiled
// program, so no two pools share one. The two handlers here have fixed names and no attributes.
// They read the pool's pointer from operand 0 (envpool's handle: the pointer's bytes, u8[8]),
// check that the pointer is a pool registered in this process, and call that pool's envpool
// handler with the caller's buffers and the one attribute it expects. Only the C API of XLA's FFI
// (xla/ffi/api/c_api.h, shipped with jaxlib) is used. CPU only: on a GPU the handle is in device
// memory.

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <shared_mutex>
#include <string>
#include <unordered_map>

#include "xla/ffi/api/c_api.h"

namespace {

struct Handlers {
  XLA_FFI_Handler* send;
  XLA_FFI_Handler* recv;
};

std::shared_mutex registry_mutex;
std::unordered_map<std::uint64_t, Handlers> registry;

XLA_FFI_Error* Fail(const XLA_FFI_Api* api, XLA_FFI_Error_Code code, const std::string& message) {
  XLA_FFI_Error_Create_Args args;
  args.struct_size = XLA_FFI_Error_Create_Args_STRUCT_SIZE;
  args.extension_start = nullptr;
  args.message = message.c_str();
  args.errc = code;
  return api->XLA_FFI_Error_Create(&args);
}

// XLA asks a handler for its FFI version and traits by calling it with this extension.
XLA_FFI_Error* Describe(const XLA_FFI_Api* api, XLA_FFI_Metadata_Extension* extension) {
  if (extension->extension_base.struct_size < XLA_FFI_Metadata_Extension_STRUCT_SIZE ||
      extension->metadata->struct_size < XLA_FFI_Metadata_STRUCT_SIZE) {
    return Fail(api, XLA_FFI_Error_Code_INVALID_ARGUMENT, "farc envpool target: metadata struct too small");
  }
  extension->metadata->api_version =
      XLA_FFI_Api_Version{XLA_FFI_Api_Version_STRUCT_SIZE, nullptr, XLA_FFI_API_MAJOR, XLA_FFI_API_MINOR};
  extension->metadata->traits = 0;
  if (extension->metadata->struct_size >= offsetof(XLA_FFI_Metadata, state_type_id) + sizeof(XLA_FFI_TypeId)) {
    extension->metadata->state_type_id = XLA_FFI_UNKNOWN_TYPE_ID;  // a stateless handler
  }
  return nullptr;
}

template <XLA_FFI_Handler* Handlers::*kMethod>
XLA_FFI_Error* Forward(XLA_FFI_CallFrame* frame) {
  const XLA_FFI_Api* api = frame->api;
  if (frame->extension_start != nullptr && frame->extension_start->type == XLA_FFI_Extension_Metadata) {
    return Describe(api, reinterpret_cast<XLA_FFI_Metadata_Extension*>(frame->extension_start));
  }
  if (frame->args.size < 1 || frame->args.types[0] != XLA_FFI_ArgType_BUFFER) {
    return Fail(api, XLA_FFI_Error_Code_INVALID_ARGUMENT, "farc envpool target: operand 0 must be the handle");
  }
  const auto* handle = static_cast<const XLA_FFI_Buffer*>(frame->args.args[0]);
  std::uint64_t pool = 0;
  if (handle->dtype != XLA_FFI_DataType_U8 || handle->rank != 1 || handle->dims[0] != sizeof(pool)) {
    return Fail(api, XLA_FFI_Error_Code_INVALID_ARGUMENT, "farc envpool target: the handle must be u8[8]");
  }
  std::memcpy(&pool, handle->data, sizeof(pool));
  XLA_FFI_Handler* target = nullptr;
  {
    std::shared_lock<std::shared_mutex> lock(registry_mutex);
    auto found = registry.find(pool);
    if (found != registry.end()) target = found->second.*kMethod;
  }
  if (target == nullptr) {
    return Fail(api, XLA_FFI_Error_Code_NOT_FOUND,
                "farc envpool target: the handle names no open envpool pool of this process (closed, or "
                "from another process)");
  }
  // envpool's handler takes the pool from an int64 attribute "handle" and ignores the rest.
  std::int64_t value = static_cast<std::int64_t>(pool);
  XLA_FFI_Scalar scalar{XLA_FFI_DataType_S64, &value};
  XLA_FFI_ByteSpan name{"handle", 6};
  XLA_FFI_ByteSpan* names[1] = {&name};
  XLA_FFI_AttrType types[1] = {XLA_FFI_AttrType_SCALAR};
  void* attrs[1] = {&scalar};
  XLA_FFI_CallFrame call = *frame;
  call.attrs = XLA_FFI_Attrs{XLA_FFI_Attrs_STRUCT_SIZE, nullptr, 1, types, names, attrs};
  XLA_FFI_Error* error = target(&call);
  frame->future = call.future;
  return error;
}

}  // namespace

extern "C" {

XLA_FFI_Error* farc_envpool_send(XLA_FFI_CallFrame* frame) { return Forward<&Handlers::send>(frame); }

XLA_FFI_Error* farc_envpool_recv(XLA_FFI_CallFrame* frame) { return Forward<&Handlers::recv>(frame); }

// A pool's pointer (its handle's bytes) and its class's envpool handlers; replaces an earlier entry.
void farc_envpool_add(std::uint64_t pool, void* send, void* recv) {
  std::unique_lock<std::shared_mutex> lock(registry_mutex);
  registry[pool] = Handlers{reinterpret_cast<XLA_FFI_Handler*>(send), reinterpret_cast<XLA_FFI_Handler*>(recv)};
}

void farc_envpool_remove(std::uint64_t pool) {
  std::unique_lock<std::shared_mutex> lock(registry_mutex);
  registry.erase(pool);
}

int farc_envpool_count() {
  std::shared_lock<std::shared_mutex> lock(registry_mutex);
  return static_cast<int>(registry.size());
}

}  // extern "C"
