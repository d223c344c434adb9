"""LightGlue inference for one query against its retrieved database images.

kornia's ``LightGlue`` runs each pair from scratch. A query matched against ten db images
repeats work that does not depend on the db image: the input projection, the positional
encoding and the first self-attention of the query. This module runs the same network
(kornia's submodules and weights, with its early stopping and point pruning) with those
computed once per query. The matches agree with kornia's (tests/test_learned.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class EncodedSide:
    """One image's keypoints as the transformer's first layer receives them."""

    descriptors: torch.Tensor  # (1, N, D) after the input projection
    encoding: torch.Tensor  # rotary positional encoding of the N keypoints


@dataclass
class EncodedQuery(EncodedSide):
    first_self_attention: torch.Tensor  # (1, N, D): layer 0's self-attention of the query


@dataclass
class PairMatches:
    query_index: torch.Tensor  # (K,) int64 into the query's keypoints
    db_index: torch.Tensor  # (K,) int64 into the db image's keypoints
    scores: torch.Tensor  # (K,) float32
    layers: int  # transformer layers run before early stopping


class OneToManyLightGlue:
    """``encode_query`` once, then ``match`` it against each db image's encoded keypoints.

    ``net`` is a kornia ``LightGlue`` with its weights; its configuration
    (``depth_confidence``, ``width_confidence``, ``filter_threshold``) is read at each call.
    """

    def __init__(self, net: nn.Module):
        if net.conf.add_scale_ori or net.conf.add_laf:
            raise ValueError("one-to-many LightGlue takes keypoint positions only")
        self.net = net

    def encode(self, keypoints: torch.Tensor, descriptors: torch.Tensor,
               image_size: torch.Tensor) -> EncodedSide:
        """(1, N, 2) pixels, (1, N, D_in) descriptors, (1, 2) (width, height)."""
        from kornia.feature.lightglue import normalize_keypoints

        positions = normalize_keypoints(keypoints, image_size)
        return EncodedSide(self.net.input_proj(descriptors.contiguous()),
                           self.net.posenc(positions))

    def encode_query(self, keypoints: torch.Tensor, descriptors: torch.Tensor,
                     image_size: torch.Tensor) -> EncodedQuery:
        side = self.encode(keypoints, descriptors, image_size)
        first = self.net.transformers[0].self_attn(side.descriptors, side.encoding)
        return EncodedQuery(side.descriptors, side.encoding, first)

    def match(self, query: EncodedQuery, db: EncodedSide) -> PairMatches:
        from kornia.feature.lightglue import filter_matches

        net, conf = self.net, self.net.conf
        m, n = query.descriptors.shape[1], db.descriptors.shape[1]
        empty = torch.zeros(0, dtype=torch.int64)
        if m == 0 or n == 0:
            return PairMatches(empty, empty, torch.zeros(0), 0)
        desc0, desc1, enc0, enc1 = query.descriptors, db.descriptors, query.encoding, db.encoding
        ind0, ind1 = torch.arange(m), torch.arange(n)
        early_stop, pruning = conf.depth_confidence > 0, conf.width_confidence > 0
        min_points = net.pruning_min_kpts(desc0.device)
        for i in range(conf.n_layers):
            layer = net.transformers[i]
            desc0 = query.first_self_attention if i == 0 else layer.self_attn(desc0, enc0)
            desc1 = layer.self_attn(desc1, enc1)
            desc0, desc1 = layer.cross_attn(desc0, desc1)
            if i == conf.n_layers - 1:
                break
            token0 = token1 = None
            if early_stop:
                token0, token1 = net.token_confidence[i](desc0, desc1)
                if net.check_if_stop(token0, token1, i, m + n):
                    break
            if pruning and desc0.shape[1] > min_points:
                keep = torch.where(net.get_pruning_mask(
                    token0, net.log_assignment[i].get_matchability(desc0), i))[1]
                ind0, desc0, enc0 = ind0[keep], desc0[:, keep], enc0.index_select(-2, keep)
            if pruning and desc1.shape[1] > min_points:
                keep = torch.where(net.get_pruning_mask(
                    token1, net.log_assignment[i].get_matchability(desc1), i))[1]
                ind1, desc1, enc1 = ind1[keep], desc1[:, keep], enc1.index_select(-2, keep)
            if desc0.shape[1] == 0 or desc1.shape[1] == 0:
                return PairMatches(empty, empty, torch.zeros(0), i + 1)
        scores, _ = net.log_assignment[i](desc0, desc1)
        match0, _, scores0, _ = filter_matches(scores, conf.filter_threshold)
        matched = torch.nonzero(match0[0] > -1).squeeze(-1)
        return PairMatches(ind0[matched], ind1[match0[0, matched]],
                           scores0[0, matched].float(), i + 1)


__all__ = ["EncodedQuery", "EncodedSide", "OneToManyLightGlue", "PairMatches"]
