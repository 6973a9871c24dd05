"""Image datasets for the tokenizers: files in the usual layouts, ArrayRecord shards, crops."""

from data_pipeline.images.files import list_images
from data_pipeline.images.records import decode_record, encode_record, pack_images, shard_paths
from data_pipeline.images.source import ImageSource, ImageStream, decode_crop

__all__ = [
  "ImageSource",
  "ImageStream",
  "decode_crop",
  "decode_record",
  "encode_record",
  "list_images",
  "pack_images",
  "shard_paths",
]
