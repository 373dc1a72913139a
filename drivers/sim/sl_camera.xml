<?xml version="1.0" encoding="utf-8"?>
<!-- GenICam description of cellctl's simulated structured-light 3D camera (drivers/sim/sl_camera.py).
     Served by Aravis' GvFakeCamera. The image registers (0x100 .. 0x138, 0x300 ..) are the ones the
     fake camera itself reads; the Scan3d block at 0x1000 is this camera's own. -->
<RegisterDescription
	ModelName="SimSL"
	VendorName="cellctl"
	StandardNameSpace="None"
	SchemaMajorVersion="1"
	SchemaMinorVersion="1"
	SchemaSubMinorVersion="0"
	MajorVersion="1"
	MinorVersion="0"
	SubMinorVersion="0"
	ToolTip="cellctl simulated structured-light camera"
	ProductGuid="6a1c2f7e-5d2b-4c5e-9b0a-3f3c1d5e7a01"
	VersionGuid="6a1c2f7e-5d2b-4c5e-9b0a-3f3c1d5e7a02"
	xmlns="http://www.genicam.org/GenApi/Version_1_1"
	xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
	xsi:schemaLocation="http://www.genicam.org/GenApi/Version_1_1 GenApiSchema_Version_1_1.xsd">

	<Category Name="Root" NameSpace="Standard">
		<pFeature>DeviceControl</pFeature>
		<pFeature>ImageFormatControl</pFeature>
		<pFeature>AcquisitionControl</pFeature>
		<pFeature>Scan3dControl</pFeature>
		<pFeature>TransportLayerControl</pFeature>
	</Category>

	<!-- ============================================================ device control -->
	<Category Name="DeviceControl" NameSpace="Standard">
		<pFeature>DeviceVendorName</pFeature>
		<pFeature>DeviceModelName</pFeature>
		<pFeature>DeviceVersion</pFeature>
		<pFeature>DeviceSerialNumber</pFeature>
		<pFeature>DeviceUserID</pFeature>
	</Category>

	<StringReg Name="DeviceVendorName" NameSpace="Standard">
		<Address>0x48</Address>
		<Length>32</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceModelName" NameSpace="Standard">
		<Address>0x68</Address>
		<Length>32</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceVersion" NameSpace="Standard">
		<Address>0x88</Address>
		<Length>32</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceSerialNumber" NameSpace="Standard">
		<Address>0xd8</Address>
		<Length>16</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceID" NameSpace="Standard">
		<Address>0xd8</Address>
		<Length>16</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<StringReg Name="DeviceUserID" NameSpace="Standard">
		<Address>0xe8</Address>
		<Length>16</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
	</StringReg>

	<!-- ============================================================ image format -->
	<Category Name="ImageFormatControl" NameSpace="Standard">
		<pFeature>SensorWidth</pFeature>
		<pFeature>SensorHeight</pFeature>
		<pFeature>Width</pFeature>
		<pFeature>Height</pFeature>
		<pFeature>OffsetX</pFeature>
		<pFeature>OffsetY</pFeature>
		<pFeature>PixelFormat</pFeature>
	</Category>

	<IntReg Name="SensorWidth" NameSpace="Standard">
		<Address>0x11c</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="SensorHeight" NameSpace="Standard">
		<Address>0x118</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- the simulated sensor has one fixed resolution -->
	<IntReg Name="Width" NameSpace="Standard">
		<Address>0x100</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="Height" NameSpace="Standard">
		<Address>0x104</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="OffsetX" NameSpace="Standard">
		<Address>0x130</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntReg Name="OffsetY" NameSpace="Standard">
		<Address>0x134</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- PFNC values -->
	<Enumeration Name="PixelFormat" NameSpace="Standard">
		<EnumEntry Name="Coord3D_ABC32f" NameSpace="Standard">
			<Value>0x026000C0</Value>
		</EnumEntry>
		<EnumEntry Name="Coord3D_C16" NameSpace="Standard">
			<Value>0x011000B8</Value>
		</EnumEntry>
		<EnumEntry Name="Coord3D_C32f" NameSpace="Standard">
			<Value>0x012000BF</Value>
		</EnumEntry>
		<EnumEntry Name="Mono16" NameSpace="Standard">
			<Value>0x01100007</Value>
		</EnumEntry>
		<EnumEntry Name="Mono8" NameSpace="Standard">
			<Value>0x01080001</Value>
		</EnumEntry>
		<pValue>PixelFormatReg</pValue>
	</Enumeration>

	<IntReg Name="PixelFormatReg" NameSpace="Custom">
		<Address>0x128</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<IntSwissKnife Name="PayloadSize" NameSpace="Standard">
		<pVariable Name="W">Width</pVariable>
		<pVariable Name="H">Height</pVariable>
		<pVariable Name="PF">PixelFormatReg</pVariable>
		<Formula>W * H * ((PF >> 16) &amp; 0xFF) / 8</Formula>
	</IntSwissKnife>

	<!-- ============================================================ acquisition -->
	<Category Name="AcquisitionControl" NameSpace="Standard">
		<pFeature>AcquisitionMode</pFeature>
		<pFeature>AcquisitionStart</pFeature>
		<pFeature>AcquisitionStop</pFeature>
		<pFeature>AcquisitionFrameRate</pFeature>
		<pFeature>TriggerMode</pFeature>
		<pFeature>ExposureTime</pFeature>
	</Category>

	<Command Name="AcquisitionStart" NameSpace="Standard">
		<pValue>AcquisitionCommandReg</pValue>
		<CommandValue>1</CommandValue>
	</Command>

	<Command Name="AcquisitionStop" NameSpace="Standard">
		<pValue>AcquisitionCommandReg</pValue>
		<CommandValue>0</CommandValue>
	</Command>

	<IntReg Name="AcquisitionCommandReg" NameSpace="Custom">
		<Address>0x124</Address>
		<Length>4</Length>
		<AccessMode>WO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Enumeration Name="AcquisitionMode" NameSpace="Standard">
		<EnumEntry Name="Continuous" NameSpace="Standard">
			<Value>1</Value>
		</EnumEntry>
		<EnumEntry Name="SingleFrame" NameSpace="Standard">
			<Value>2</Value>
		</EnumEntry>
		<EnumEntry Name="MultiFrame" NameSpace="Standard">
			<Value>3</Value>
		</EnumEntry>
		<pValue>AcquisitionModeReg</pValue>
	</Enumeration>

	<IntReg Name="AcquisitionModeReg" NameSpace="Custom">
		<Address>0x12c</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- frames per second, stored as a frame period in microseconds -->
	<Converter Name="AcquisitionFrameRate" NameSpace="Standard">
		<FormulaTo>1000000 / FROM</FormulaTo>
		<FormulaFrom>1000000 / TO</FormulaFrom>
		<pValue>AcquisitionFramePeriod</pValue>
		<Slope>Decreasing</Slope>
	</Converter>

	<Integer Name="AcquisitionFramePeriod" NameSpace="Custom">
		<pValue>AcquisitionFramePeriodReg</pValue>
		<Min>10000</Min>
		<Max>10000000</Max>
	</Integer>

	<IntReg Name="AcquisitionFramePeriodReg" NameSpace="Custom">
		<Address>0x138</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Enumeration Name="TriggerMode" NameSpace="Standard">
		<EnumEntry Name="Off" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<pValue>TriggerModeReg</pValue>
	</Enumeration>

	<IntReg Name="TriggerModeReg" NameSpace="Custom">
		<Address>0x300</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- microseconds -->
	<Integer Name="ExposureTime" NameSpace="Standard">
		<pValue>ExposureTimeReg</pValue>
		<Min>100</Min>
		<Max>1000000</Max>
	</Integer>

	<IntReg Name="ExposureTimeReg" NameSpace="Custom">
		<Address>0x120</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- ============================================================ Scan3d (SFNC) -->
	<Category Name="Scan3dControl" NameSpace="Standard">
		<pFeature>Scan3dDistanceUnit</pFeature>
		<pFeature>Scan3dOutputMode</pFeature>
		<pFeature>Scan3dCoordinateSystem</pFeature>
		<pFeature>Scan3dCoordinateSelector</pFeature>
		<pFeature>Scan3dCoordinateScale</pFeature>
		<pFeature>Scan3dCoordinateOffset</pFeature>
		<pFeature>Scan3dInvalidDataFlag</pFeature>
		<pFeature>Scan3dInvalidDataValue</pFeature>
		<pFeature>Scan3dFocalLength</pFeature>
		<pFeature>Scan3dPrincipalPointU</pFeature>
		<pFeature>Scan3dPrincipalPointV</pFeature>
	</Category>

	<Enumeration Name="Scan3dDistanceUnit" NameSpace="Standard">
		<EnumEntry Name="Millimeter" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<EnumEntry Name="Meter" NameSpace="Custom">
			<Value>1</Value>
		</EnumEntry>
		<pValue>Scan3dDistanceUnitReg</pValue>
	</Enumeration>

	<IntReg Name="Scan3dDistanceUnitReg" NameSpace="Custom">
		<Address>0x1044</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- follows the pixel format: ABC formats are a calibrated grid, C formats a projected depth map -->
	<Enumeration Name="Scan3dOutputMode" NameSpace="Standard">
		<EnumEntry Name="CalibratedABC_Grid" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<EnumEntry Name="ProjectedC" NameSpace="Standard">
			<Value>1</Value>
		</EnumEntry>
		<pValue>Scan3dOutputModeValue</pValue>
	</Enumeration>

	<IntSwissKnife Name="Scan3dOutputModeValue" NameSpace="Custom">
		<pVariable Name="PF">PixelFormatReg</pVariable>
		<Formula>(PF = 0x026000C0) ? 0 : 1</Formula>
	</IntSwissKnife>

	<Enumeration Name="Scan3dCoordinateSystem" NameSpace="Standard">
		<EnumEntry Name="Cartesian" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<pValue>Scan3dCoordinateSystemReg</pValue>
	</Enumeration>

	<IntReg Name="Scan3dCoordinateSystemReg" NameSpace="Custom">
		<Address>0x104c</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Enumeration Name="Scan3dCoordinateSelector" NameSpace="Standard">
		<EnumEntry Name="CoordinateA" NameSpace="Standard">
			<Value>0</Value>
		</EnumEntry>
		<EnumEntry Name="CoordinateB" NameSpace="Standard">
			<Value>1</Value>
		</EnumEntry>
		<EnumEntry Name="CoordinateC" NameSpace="Standard">
			<Value>2</Value>
		</EnumEntry>
		<pValue>Scan3dCoordinateSelectorReg</pValue>
		<pSelected>Scan3dCoordinateScale</pSelected>
		<pSelected>Scan3dCoordinateOffset</pSelected>
	</Enumeration>

	<IntReg Name="Scan3dCoordinateSelectorReg" NameSpace="Custom">
		<Address>0x1000</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- distance units per raw value and offset, distance units. Integer formats (Coord3D_C16) use the
	     per-coordinate registers; float formats carry distance units directly (scale 1, offset 0). -->
	<SwissKnife Name="Scan3dCoordinateScale" NameSpace="Standard">
		<pVariable Name="PF">PixelFormatReg</pVariable>
		<pVariable Name="S">Scan3dCoordinateScaleReg</pVariable>
		<Formula>(PF = 0x011000B8) ? S : 1</Formula>
	</SwissKnife>

	<FloatReg Name="Scan3dCoordinateScaleReg" NameSpace="Custom">
		<Address>0x1010</Address>
		<pIndex Offset="4">Scan3dCoordinateSelectorReg</pIndex>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<SwissKnife Name="Scan3dCoordinateOffset" NameSpace="Standard">
		<pVariable Name="PF">PixelFormatReg</pVariable>
		<pVariable Name="O">Scan3dCoordinateOffsetReg</pVariable>
		<Formula>(PF = 0x011000B8) ? O : 0</Formula>
	</SwissKnife>

	<FloatReg Name="Scan3dCoordinateOffsetReg" NameSpace="Custom">
		<Address>0x1020</Address>
		<pIndex Offset="4">Scan3dCoordinateSelectorReg</pIndex>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<Boolean Name="Scan3dInvalidDataFlag" NameSpace="Standard">
		<pValue>Scan3dInvalidDataFlagReg</pValue>
		<OnValue>1</OnValue>
		<OffValue>0</OffValue>
	</Boolean>

	<IntReg Name="Scan3dInvalidDataFlagReg" NameSpace="Custom">
		<Address>0x1040</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<!-- raw value that marks a pixel without a measurement (all coordinates of such a pixel carry it) -->
	<FloatReg Name="Scan3dInvalidDataValue" NameSpace="Standard">
		<Address>0x1030</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<!-- pinhole model of the depth map, pixels -->
	<FloatReg Name="Scan3dFocalLength" NameSpace="Standard">
		<Address>0x1050</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<FloatReg Name="Scan3dPrincipalPointU" NameSpace="Standard">
		<Address>0x1054</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<FloatReg Name="Scan3dPrincipalPointV" NameSpace="Standard">
		<Address>0x1058</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Endianess>BigEndian</Endianess>
	</FloatReg>

	<!-- ============================================================ transport layer -->
	<Category Name="TransportLayerControl" NameSpace="Standard">
		<pFeature>GevSCPSPacketSize</pFeature>
		<pFeature>GevTimestampTickFrequency</pFeature>
	</Category>

	<MaskedIntReg Name="GevSCPSPacketSize" NameSpace="Standard">
		<Address>0xd04</Address>
		<Length>4</Length>
		<AccessMode>RW</AccessMode>
		<pPort>Device</pPort>
		<LSB>31</LSB>
		<MSB>16</MSB>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</MaskedIntReg>

	<IntReg Name="GevTimestampTickFrequency" NameSpace="Standard">
		<Address>0x940</Address>
		<Length>4</Length>
		<AccessMode>RO</AccessMode>
		<pPort>Device</pPort>
		<Sign>Unsigned</Sign>
		<Endianess>BigEndian</Endianess>
	</IntReg>

	<Integer Name="TLParamsLocked" NameSpace="Standard">
		<Value>0</Value>
		<Min>0</Min>
		<Max>1</Max>
	</Integer>

	<Port Name="Device" NameSpace="Standard">
	</Port>

</RegisterDescription>
