"""Upload metadata that once got a 500 or was wrongly accepted: each is refused naming its field."""

from __future__ import annotations

import pytest

from service.ingest.channels import parse_channels
from service.ingest.errors import InvalidMetadataError
from service.ingest.metadata import RunMetadata

BASE = {"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10}


@pytest.mark.parametrize("start", ["0001-01-01T00:00:00+14:00", "9999-12-31T00:00:00", "1970-01-01T00:00:00"])
def test_an_implausible_start_time_is_refused(start):
    with pytest.raises(InvalidMetadataError) as exc:
        RunMetadata.from_mapping({**BASE, "start_time": start})
    assert exc.value.field == "start_time"


def test_a_plausible_start_time_is_kept_in_its_zone():
    meta = RunMetadata.from_mapping({**BASE, "start_time": "2025-03-01T10:15:00+01:00"})
    assert meta.start_time.isoformat() == "2025-03-01T10:15:00+01:00"


@pytest.mark.parametrize("channels", ["[]", "[" * 30_000 + "]" * 30_000])
def test_an_empty_or_absurdly_nested_mapping_is_refused(channels):
    with pytest.raises(InvalidMetadataError) as exc:
        RunMetadata.from_mapping({**BASE, "channels": channels})
    assert exc.value.field == "channels" and len(str(exc.value)) < 2000


@pytest.mark.parametrize("key", ["record", "point"])
def test_a_record_or_point_number_must_be_an_integer(key):
    with pytest.raises(InvalidMetadataError) as exc:
        parse_channels(f'[{{"{key}": true, "role": "lateral", "position": 0.08}}]')
    assert exc.value.field == f"channels[0].{key}"
