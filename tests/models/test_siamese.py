"""SiameseHead: shapes, score range, shared projection, one-pass scoring."""

from __future__ import annotations

import pytest
import torch

from egoloc.errors import InputError
from egoloc.models.siamese import HeadConfig, SiameseHead


@pytest.fixture()
def head() -> SiameseHead:
    torch.manual_seed(0)
    return SiameseHead(HeadConfig(in_channels=16, channels=8, hidden=32, embed_dim=12, groups=4))


def test_shapes_and_score_range(head):
    crops, props = torch.randn(3, 16, 5, 5), torch.randn(3, 7, 16, 5, 5) * 10
    scores = head(crops, props)
    assert scores.shape == (3, 7) and scores.dtype == torch.float32
    assert torch.all((scores >= 0) & (scores <= 1))
    assert head.embed(props[0]).shape == (7, 12)
    assert head.logits(head.embed(crops), head.embed(props[0])).shape == (3, 7)


def test_forward_is_sigmoid_of_pairwise_logits(head):
    head.eval()  # inference: an embedding depends on its RoI alone
    crops, props = torch.randn(2, 16, 5, 5), torch.randn(2, 4, 16, 5, 5)
    scores = head(crops, props)
    for b in range(2):
        pair = head.logits(head.embed(crops[b : b + 1]), head.embed(props[b]))[0]
        torch.testing.assert_close(scores[b], torch.sigmoid(pair), atol=1e-5, rtol=1e-5)


def test_embedding_does_not_depend_on_the_batch(head):
    """At inference, embedding proposals once and scoring many queries equals scoring each
    alone."""
    head.eval()
    props = torch.randn(9, 16, 5, 5)
    queries = torch.randn(4, 16, 5, 5)
    together = head.logits(head.embed(queries), head.embed(props))
    for q in range(4):
        alone = head.logits(head.embed(queries[q : q + 1]), head.embed(props[q : q + 2]))
        torch.testing.assert_close(alone[0], together[q, q : q + 2], atol=1e-5, rtol=1e-5)


def test_bilinear_with_bias_known_answer(head):
    with torch.no_grad():
        head.bilinear.copy_(torch.eye(12) * 2.0)
        head.bias.fill_(-1.0)
        head.log_scale.fill_(0.0)  # scale 1
    q, p = torch.zeros(1, 12), torch.zeros(2, 12)
    q[0, 0], p[0, 0], p[1, 1] = 1.0, 3.0, 5.0
    torch.testing.assert_close(head.logits(q, p), torch.tensor([[5.0, -1.0]]))


def test_embeddings_are_unit_vectors_spread_from_the_start(head):
    head.train()
    emb = head.embed(torch.randn(64, 16, 5, 5).abs())  # positive features share a component
    torch.testing.assert_close(emb.norm(dim=1), torch.ones(64))
    cos = (emb @ emb.T).detach()
    assert float(cos[~torch.eye(64, dtype=torch.bool)].mean().abs()) < 0.1


def test_gradients_reach_every_parameter(head):
    scores = head(torch.randn(2, 16, 5, 5), torch.randn(2, 3, 16, 5, 5))
    scores.sum().backward()
    for name, p in head.named_parameters():
        assert p.grad is not None, name


def test_bad_input(head):
    with pytest.raises(ValueError, match="roi_feats"):
        head.embed(torch.randn(2, 8, 5, 5))
    with pytest.raises(InputError, match="groups"):
        HeadConfig(channels=10, groups=4)
