//! An insert request off the wire, as the replay server's gRPC intake reads it: protobuf
//! decoding, the check of every field, and the conversion to a domain batch must refuse bad
//! input with an error, never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use proto::domain::InsertBatch;
use proto::v1;

fuzz_target!(|data: &[u8]| {
    let Ok(request) = v1::InsertRequest::decode(data) else { return };
    if proto::convert::check_insert_request(&request).is_ok() {
        let _ = InsertBatch::try_from(request);
    }
});
