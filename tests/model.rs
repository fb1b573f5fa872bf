//! Network structure: parameter counts from the built modules.

use burn::tensor::Device;
use ppsurf_stream::model::net::{NetConfig, PpsurfNet};

#[test]
fn paper_profile_has_the_published_parameter_counts() {
    let net = PpsurfNet::new(&NetConfig::paper(), &Device::flex());
    let c = net.param_counts();
    assert_eq!(c.encoder, 12_798_516, "encoder");
    assert_eq!(c.decoder, 346_176, "decoder");
    assert_eq!(c.local, 471_297, "local");
    assert_eq!(c.head, 133_122, "head");
    assert_eq!(c.total, 13_749_111);
}

