//! Regression tests of what the fuzzer found, each named after the bug it pins
//! (docs/reports/request-fuzzer.md), run on the fuzzer's own fixture.

use tonic::Code;

use super::calls::{Call, Reply, StreamInput};
use super::fixture::{Caller, Fixture};

/// Seed 34, case 1000-odd: a StepStream message that does not decode as a StepRequest ended
/// the stream with tonic's INTERNAL "failed to decode Protobuf message"; it is the client's
/// bad request, INVALID_ARGUMENT. Both tails the fuzzer sent: bytes that are no StepRequest,
/// and a frame whose header promises more bytes than follow.
#[test]
fn a_step_stream_message_that_is_no_step_request_is_invalid_argument() {
    let fx = Fixture::build();
    for tail in [vec![2u8, 90], vec![2u8, 90, 7]] {
        let input = StreamInput {
            requests: Vec::new(),
            tail: Some(tail.clone()),
        };
        let outcome = fx
            .rt
            .block_on(Call::StepStream(input).run(fx.ctx.clone(), Caller::Owner));
        match outcome {
            Ok(Reply::Refused(s)) => {
                assert_eq!(s.code(), Code::InvalidArgument, "tail {tail:?}: {s:?}");
                assert!(s.message().contains("not a StepRequest"), "{s:?}");
            }
            other => panic!("tail {tail:?}: {other:?}"),
        }
    }
}
